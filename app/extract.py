"""`facerecon extract`: a CT in, skin and skull surfaces plus a provenance record and a preview out."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facerecon.provenance import environment, hash_input, write_json
from facerecon.volume.io import Progress, load_volume
from facerecon.volume.mesh import write_ply
from facerecon.volume.surfaces import DEFAULT_MIN_PIECE_FRACTION, DEFAULT_TARGET_TRIANGLES, extract_surfaces


@dataclass(frozen=True)
class ExtractOptions:
    series_uid: str | None = None
    skin_hu: float | None = None
    bone_hu: float | None = None
    target_triangles: int = DEFAULT_TARGET_TRIANGLES
    smooth_iterations: int = 0
    min_piece_fraction: float = DEFAULT_MIN_PIECE_FRACTION
    preview: bool = True


def scaled(progress: Progress | None, lo: float, hi: float) -> Progress | None:
    """A progress callback mapping [0, 1] onto [lo, hi] of `progress`."""
    if progress is None:
        return None
    return lambda f, msg: progress(lo + (hi - lo) * f, msg)


def run_extract(
    input_path: str | Path, out_dir: str | Path, options: ExtractOptions = ExtractOptions(), *,
    progress: Progress | None = None, keep: dict | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Load `input_path`, extract skin and skull, write them with ``extract.json`` and ``preview.png``.

    All results are computed before the first file is written; every file is written through a temporary
    file and a rename, ``extract.json`` last, so a failed run leaves earlier results intact.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    volume = load_volume(input_path, series_uid=options.series_uid, progress=scaled(progress, 0.0, 0.3))
    timings["load"] = time.perf_counter() - t0
    t = time.perf_counter()
    surfaces = extract_surfaces(
        volume,
        skin_hu=options.skin_hu,
        bone_hu=options.bone_hu,
        target_triangles=options.target_triangles,
        smooth_iterations=options.smooth_iterations,
        min_piece_fraction=options.min_piece_fraction,
        progress=scaled(progress, 0.3, 0.85),
    )
    timings["surfaces"] = time.perf_counter() - t
    t = time.perf_counter()
    source_hash = hash_input(input_path, volume.meta.get("data_files", ()))
    timings["hash"] = time.perf_counter() - t

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    comment = [f"facerecon extract of {Path(input_path).name}", f"input sha256 {source_hash['sha256']}"]
    if progress:
        progress(0.87, "writing surfaces")
    t = time.perf_counter()
    write_ply(surfaces.skin, out / "skin.ply", comments=comment + [f"skin iso-level {surfaces.thresholds.skin:.1f}"])
    write_ply(surfaces.skull, out / "skull.ply", comments=comment + [f"bone iso-level {surfaces.thresholds.bone:.1f}"])
    timings["write_meshes"] = time.perf_counter() - t
    if options.preview:
        if progress:
            progress(0.92, "rendering preview")
        t = time.perf_counter()
        from facerecon.render import render_skull_in_skin

        render_skull_in_skin(surfaces.skin, surfaces.skull, out / "preview.png", title=Path(input_path).name,
                             provenance={"Software": "facerecon extract", "Source": " ".join(comment),
                                         "Comment": f"skin {surfaces.thresholds.skin:.1f} HU, "
                                                    f"bone {surfaces.thresholds.bone:.1f} HU; frame LPS"})  # fmt: skip
        timings["preview"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    record = {
        "tool": "facerecon extract",
        "input": {**source_hash, "format": volume.meta.get("format")},
        "volume": {**volume.describe(), "meta": _meta_for_record(volume.meta)},
        "thresholds": surfaces.thresholds.as_dict(),
        "parameters": {
            "series_uid": options.series_uid,
            "skin_hu_given": options.skin_hu,
            "bone_hu_given": options.bone_hu,
            **surfaces.info["parameters"],
        },
        "skin": surfaces.info["skin"],
        "skull": surfaces.info["skull"],
        "foreign_objects": surfaces.info.get("foreign_objects"),
        "outputs": {
            "skin.ply": "outer skin, binary PLY, vertices in the CT's LPS mm, outward normals",
            "skull.ply": "cranium and mandible, binary PLY, LPS mm, outward normals",
            **({"preview.png": "front and left renders: skull inside translucent skin"} if options.preview else {}),
        },
        "timings_s": {**{k: round(v, 3) for k, v in timings.items()}, **surfaces.info["timings_s"]},
        "environment": environment(),
    }
    write_json(out / "extract.json", record)
    if progress:
        progress(1.0, "done")
    if keep is not None:  # for a following reconstruct in the same process
        keep["prepared"] = (volume, surfaces)
    return record


def _meta_for_record(meta: dict[str, Any]) -> dict[str, Any]:
    """Volume metadata fit for JSON (long per-file lists shortened)."""
    out = {}
    for key, value in meta.items():
        if isinstance(value, (list, tuple)) and len(value) > 50:
            value = list(value[:50]) + [f"... {len(value) - 50} more"]
        out[key] = value
    return out
