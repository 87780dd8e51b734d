"""`facerecon evaluate`: a reconstruction folder compared with the true skin of its CT."""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.cli import CliError
from facerecon.fitting.evaluate import REGIONS, SIGN_NOTE, evaluate, true_depths
from facerecon.fitting.landmarks import read_markups
from facerecon.provenance import environment, hash_input, sha256_file, write_json
from facerecon.volume.io import Progress, load_volume
from facerecon.volume.mesh import atomic_write_bytes, read_ply, write_ply
from facerecon.volume.surfaces import extract_surfaces

#: Colour ramp of the error map (mm): blue = too thin, white = right, red = too thick; clipped at ±LIMIT.
COLOUR_LIMIT_MM = 10.0


def error_colours(signed: np.ndarray, limit: float = COLOUR_LIMIT_MM) -> np.ndarray:
    """(N, 3) uint8 diverging colours for signed distances; grey where the value is NaN (outside the face)."""
    t = np.clip(np.nan_to_num(signed, nan=0.0) / limit, -1.0, 1.0)
    blue, white, red = np.array([33, 102, 172]), np.array([247, 247, 247]), np.array([178, 24, 43])
    out = np.where(t[:, None] < 0, white + (blue - white) * (-t[:, None]), white + (red - white) * t[:, None])
    out[np.isnan(signed)] = (150, 150, 150)
    return np.rint(out).astype(np.uint8)


def run_evaluate(folder: Path, *, truth: Path | None = None, progress: Progress | None = None,
                 prepared=None) -> dict[str, Any]:  # fmt: skip
    """Write ``metrics.json``, ``error_map.ply``, ``distances.csv``, ``report.html`` and ``report.pdf`` into the
    reconstruction `folder`. `prepared` may pass ``(volume, surfaces)`` of the truth CT already extracted at the
    levels the reconstruction used (the demo does), so it is not segmented again."""
    t0 = time.perf_counter()
    record_path = folder / "reconstruction.json"
    if not record_path.is_file():
        raise CliError(f"{folder}: not a reconstruction folder (no reconstruction.json); run facerecon reconstruct")
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CliError(f"{record_path}: unreadable reconstruction record ({exc})") from None
    recon = read_ply(folder / "reconstruction.ply")
    landmarks = read_markups(folder / "skull_landmarks.mrk.json")
    truth_path = truth or Path(record["input"]["path"])
    if progress:
        progress(0.05, f"true skin from {truth_path.name}")
    if prepared is None:
        volume = load_volume(truth_path)
        thresholds = record.get("parameters", {}).get("thresholds", {})
        surfaces = extract_surfaces(volume, skin_hu=thresholds.get("skin_hu"), bone_hu=thresholds.get("bone_hu"))
    else:
        volume, surfaces = prepared
    if progress:
        progress(0.6, "exact distances")
    result = evaluate(recon, surfaces.skin, landmarks)
    depths = {k: v["depth_mm"] for k, v in record.get("depths", {}).items()}
    normals = {k: v["normal"] for k, v in record.get("depths", {}).items()}
    landmark_rows = true_depths(landmarks, normals, depths, surfaces.skin)
    if progress:
        progress(0.85, "writing")
    region_names = np.array(["outside"] + list(REGIONS))
    label = region_names[result.recon_region.astype(int) + 1]
    scalars = {"signed_mm": np.nan_to_num(result.recon_signed, nan=0.0).astype(np.float32),
               "in_face": (result.recon_region >= 0).astype(np.float32),
               "region": result.recon_region.astype(np.float32)}  # fmt: skip
    comments = [f"facerecon evaluate of {folder.name}", f"truth sha256 {hash_input(truth_path)['sha256']}",
                f"signed_mm: {SIGN_NOTE}; 0 outside the face (in_face = 0)"]  # fmt: skip
    write_ply(recon, folder / "error_map.ply", comments=comments, vertex_scalars=scalars,
              vertex_colors=error_colours(result.recon_signed))  # fmt: skip
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["x", "y", "z", "signed_mm", "region"])
    for (x, y, z), d, r in zip(recon.vertices, result.recon_signed, label, strict=True):
        w.writerow([f"{x:.3f}", f"{y:.3f}", f"{z:.3f}", "" if np.isnan(d) else f"{d:.3f}", r])
    atomic_write_bytes(folder / "distances.csv", [buf.getvalue().encode("ascii")])
    metrics = {
        **result.metrics,
        "landmarks": landmark_rows,
        "units": "mm",
        "frame": "LPS",
        "inputs": {"reconstruction": sha256_file(folder / "reconstruction.ply"),
                   "truth": hash_input(truth_path), "reconstruction_record": sha256_file(record_path)},  # fmt: skip
        "thresholds": surfaces.thresholds.as_dict(),
        "distance_method": ("exact point-to-triangle in float64 (bounding-volume hierarchy over every triangle); "
                            "sign from the closest triangle's normal where the closest point is inside it, from the "
                            "angle-weighted pseudo-normal where it is on an edge or a corner (Baerentzen & Aanaes "
                            "2005)"),
        "timings_s": {"total": round(time.perf_counter() - t0, 3)},
        "environment": environment(),
    }
    write_json(folder / "metrics.json", metrics)
    if progress:
        progress(0.9, "report")
    from facerecon.report import write_report  # renders through VTK: imported only when needed

    write_report(folder, evaluation=result, recon=recon, truth_skin=surfaces.skin, skull=surfaces.skull,
                 metrics=metrics, record=record, landmarks=landmarks)  # fmt: skip
    if progress:
        progress(1.0, "done")
    return metrics
