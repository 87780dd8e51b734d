"""`facerecon landmarks`: a CT (or an extract folder) in, automatic skull landmarks with confidences out."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.extract import scaled
from facerecon.fitting.autolandmarks import Detection, DetectOptions, FieldOfView, detect_landmarks
from facerecon.fitting.landmarks import write_markups
from facerecon.fitting.skull_atlas import load_atlas
from facerecon.provenance import environment, hash_input, sha256_file, write_json
from facerecon.resources import resource_path
from facerecon.volume.errors import VolumeError
from facerecon.volume.io import Progress, load_volume
from facerecon.volume.mesh import atomic_write_bytes, read_ply
from facerecon.volume.surfaces import extract_surfaces

OUTPUTS = {
    "skull_landmarks.mrk.json": "the 38 catalogue skull landmarks, 3D Slicer markups, LPS mm; undefined where the "
                                "anatomy is not in the scan; description = reason and confidence",
    "guides.json": "hint guides for the reconstruction (LPS mm), with how each was obtained",
    "landmarks.json": "confidences, reasons, orientation (midsagittal plane, Frankfort horizontal, rotation from the "
                      "scanner axes), registration figures, timings and provenance",
    "landmarks.png": "labelled front and side views of the skull in the head's own frame, coloured by confidence",
}  # fmt: skip


@dataclass(frozen=True)
class LandmarksJob:
    input: Path  # a CT, or a folder written by `facerecon extract`
    out: Path
    series_uid: str | None = None
    render: bool = True


def atlas_provenance() -> dict[str, Any]:
    """Version and file hashes of the shipped reference skull."""
    folder = resource_path("skull_atlas")
    info = json.loads((folder / "atlas.json").read_text())
    return {"version": info["version"], "credit": info["source"]["credit"],
            "sha256": {f: sha256_file(folder / f) for f in ("skull_atlas.npz", "skull_landmarks.mrk.json",
                                                             "guides.json")}}  # fmt: skip


def detect_on(skull, field_of_view: FieldOfView, axes_known: bool) -> Detection:
    """Automatic landmarks on `skull` with the shipped reference skull, the CT's field of view and whether its
    patient axes can be trusted (the detection records its parameters in ``info["parameters"]``)."""
    return detect_landmarks(skull, field_of_view=field_of_view, atlas=load_atlas(),
                            options=DetectOptions(axes_known=axes_known))  # fmt: skip


def write_detection(det: Detection, skull, out: Path, *, provenance: dict[str, Any], title: str,
                    render: bool = True) -> dict[str, str]:  # fmt: skip
    """Write the markups, guides and (optionally) the picture of a detection into `out`; returns the file list."""
    out.mkdir(parents=True, exist_ok=True)
    lm = det.landmarks
    described = type(lm)(lm.names, lm.points_lps, lm.status,
                         [f"{d} [confidence {det.confidence[n]:.2f}]" for n, d in zip(lm.names, lm.descriptions,
                                                                                        strict=True)],
                         dict(lm.info))  # fmt: skip
    write_markups(described, out / "skull_landmarks.mrk.json", name="automatic skull landmarks",
                  provenance={**provenance, "automatic": True, "confidence": det.confidence})  # fmt: skip
    guides = {"frame": "LPS", "units": "mm", "automatic": True,
              "points": {k: [round(float(c), 4) for c in v] for k, v in det.guides.items()},
              "notes": det.guide_notes, "facerecon": provenance}  # fmt: skip
    atomic_write_bytes(out / "guides.json", [json.dumps(guides, indent=1).encode()])
    files = {k: v for k, v in OUTPUTS.items() if k != "landmarks.png" and k != "landmarks.json"}
    if render:
        from facerecon.render import render_landmarks

        text = {"Software": "facerecon landmarks", "Source": json.dumps(provenance)[:2000]}
        render_landmarks(skull, lm, out / "landmarks.png", title=title, confidence=det.confidence, frame=det.frame,
                         provenance=text)  # fmt: skip
        files["landmarks.png"] = OUTPUTS["landmarks.png"]
    return files


def _from_extract_folder(folder: Path):
    """Skull, field of view, axes flag and input record from a folder written by `facerecon extract`."""
    try:
        record = json.loads((folder / "extract.json").read_text())
        skull = read_ply(folder / "skull.ply")
        vol = record["volume"]
        fov = FieldOfView(np.asarray(vol["ijk_to_lps"], float), tuple(vol["shape_ijk"]))
        source = {**record["input"], "extract_folder": str(folder.resolve()),
                  "skull.ply_sha256": sha256_file(folder / "skull.ply")}  # fmt: skip
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise VolumeError(folder, f"not a usable `facerecon extract` folder (needs extract.json and skull.ply): "
                                  f"{exc}") from None  # fmt: skip
    axes_known = bool(vol.get("meta", {}).get("orientation_known", True))
    return skull, fov, axes_known, source


def run_landmarks(job: LandmarksJob, *, progress: Progress | None = None) -> dict[str, Any]:
    """Everything `facerecon landmarks` does; returns the record written to ``landmarks.json``."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if job.input.is_dir() and (job.input / "extract.json").is_file():
        skull, fov, axes_known, source = _from_extract_folder(job.input)
        timings["read_extract_folder"] = time.perf_counter() - t0
    else:
        volume = load_volume(job.input, series_uid=job.series_uid, progress=scaled(progress, 0.0, 0.2))
        timings["load"] = time.perf_counter() - t0
        t = time.perf_counter()
        surfaces = extract_surfaces(volume, progress=scaled(progress, 0.2, 0.6))
        timings["extract"] = time.perf_counter() - t
        skull, fov = surfaces.skull, FieldOfView.of(volume)
        axes_known = bool(volume.meta.get("orientation_known", True))
        source = {**hash_input(job.input, volume.meta.get("data_files", ())), "format": volume.meta.get("format"),
                  "bone_hu": surfaces.thresholds.bone}  # fmt: skip
    if progress:
        progress(0.65, "registering the reference skull")
    t = time.perf_counter()
    det = detect_on(skull, fov, axes_known)
    timings["detect"] = time.perf_counter() - t
    prov = {"tool": "facerecon landmarks", "input_sha256": source.get("sha256"), "atlas": atlas_provenance()}
    if progress:
        progress(0.85, "writing")
    t = time.perf_counter()
    files = write_detection(det, skull, job.out, provenance=prov, title=job.input.name, render=job.render)
    timings["write_and_render"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    record = {
        "tool": "facerecon landmarks",
        "input": source,
        "atlas": prov["atlas"],
        "parameters": {**det.info["parameters"], "series_uid": job.series_uid},
        **det.summary(),
        "outputs": {**files, "landmarks.json": OUTPUTS["landmarks.json"]},
        "timings_s": {**{k: round(v, 3) for k, v in timings.items()},
                      **{f"detect.{k}": v for k, v in det.info["timings_s"].items()}},  # fmt: skip
        "environment": environment(),
    }
    write_json(job.out / "landmarks.json", record)
    if progress:
        progress(1.0, "done")
    return record
