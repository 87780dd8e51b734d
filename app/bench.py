"""`facerecon bench`: speed and memory figures on the real data, with reference methods timed in the same run."""

from __future__ import annotations

import os
import statistics
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

from facerecon.cli import CliError
from facerecon.provenance import environment, write_json

TARGETS = {
    "pipeline_total_s_max": 8.0,
    "isosurface_vs_skimage_min": 5.0,
    "load_peak_memory": "<= 2 x volume + 300 MB",
}


def find_data_dir(data_dir: str | Path | None) -> Path:
    """The shared data folder: `data_dir`, $FACERECON_DATA, or ../shared/data from here or from the checkout."""
    candidates = [Path(data_dir)] if data_dir else []
    if os.environ.get("FACERECON_DATA"):
        candidates.append(Path(os.environ["FACERECON_DATA"]))
    checkout = Path(__file__).resolve().parents[1]
    candidates += [Path.cwd() / ".." / "shared" / "data", checkout / ".." / "shared" / "data"]
    for c in candidates:
        if (c / "vhf-head" / "dicom").is_dir():
            return c.resolve()
    raise CliError(
        f"{candidates[0]}: the benchmark needs the shared data (vhf-head/dicom); pass --data DIR or set FACERECON_DATA"
    )


def _median_time(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    times, result = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def run_bench(*, json_path: str | Path | None = None, data_dir: str | Path | None = None, repeat: int = 3) -> dict:
    """Run every benchmark, print a table and optionally write ``{"seconds", "ratios", "memory_mb", ...}``."""
    from skimage import measure

    from facerecon.extract import run_extract
    from facerecon.volume import _vtk
    from facerecon.volume.io import load_volume
    from facerecon.volume.surfaces import choose_thresholds

    data = find_data_dir(data_dir)
    dicom = data / "vhf-head" / "dicom"
    seconds: dict[str, float] = {}
    ratios: dict[str, float] = {}
    memory: dict[str, float] = {}

    print(f"facerecon bench on {dicom} (median of {repeat})")
    tracemalloc.start()
    volume = load_volume(dicom)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    vol_mb = volume.hu.nbytes / 2**20
    memory.update({"volume": round(vol_mb, 1), "load_peak": round(peak / 2**20, 1),
                   "load_peak_limit": round(2 * vol_mb + 300, 1)})  # fmt: skip
    seconds["load_dicom"], volume = _median_time(lambda: load_volume(dicom), repeat)

    thresholds = choose_thresholds(volume)
    seconds["isosurface_flying_edges"], (_, faces) = _median_time(
        lambda: _vtk.flying_edges(volume.hu, thresholds.skin), repeat
    )
    seconds["isosurface_skimage"], (_, sk_faces, _, _) = _median_time(
        lambda: measure.marching_cubes(volume.hu, level=thresholds.skin), max(1, repeat - 1)
    )
    ratios["isosurface_vs_skimage"] = seconds["isosurface_skimage"] / seconds["isosurface_flying_edges"]
    counts = {"flying_edges_triangles": int(len(faces)), "skimage_triangles": int(len(sk_faces))}

    records = []
    with tempfile.TemporaryDirectory(prefix="facerecon-bench-") as tmp:
        def pipeline() -> dict:
            record = run_extract(dicom, Path(tmp) / "out")
            records.append(record)
            return record

        seconds["pipeline_total"], record = _median_time(pipeline, repeat)
    stage_keys = ("thresholds", "skin_isosurface", "skin_pieces", "skin_decimate", "skull_isosurface",
                  "skull_pieces", "skull_decimate", "write_meshes", "preview", "hash")  # fmt: skip
    for key in stage_keys:
        values = [r["timings_s"][key] for r in records if key in r["timings_s"]]
        if values:
            seconds[f"extract.{key}"] = statistics.median(values)

    result = {
        "seconds": {k: round(v, 4) for k, v in seconds.items()},
        "ratios": {k: round(v, 2) for k, v in ratios.items()},
        "memory_mb": memory,
        "counts": counts,
        "targets": TARGETS,
        "input": str(dicom),
        "shape_kji": list(volume.hu.shape),
        "environment": environment(),
    }
    print(f"{'stage':<34}{'seconds':>10}")
    for k, v in result["seconds"].items():
        print(f"  {k:<32}{v:>10.3f}")
    print("ratios (same run):")
    for k, v in result["ratios"].items():
        print(f"  {k:<32}{v:>10.2f}x")
    print(f"memory: volume {memory['volume']} MB, load peak {memory['load_peak']} MB "
          f"(limit {memory['load_peak_limit']} MB)")  # fmt: skip
    print(f"targets: pipeline_total <= {TARGETS['pipeline_total_s_max']} s -> "
          f"{'met' if seconds['pipeline_total'] <= TARGETS['pipeline_total_s_max'] else 'MISSED'}; "
          f"isosurface_vs_skimage >= {TARGETS['isosurface_vs_skimage_min']} -> "
          f"{'met' if ratios['isosurface_vs_skimage'] >= TARGETS['isosurface_vs_skimage_min'] else 'MISSED'}; "
          f"memory -> {'met' if memory['load_peak'] <= memory['load_peak_limit'] else 'MISSED'}")  # fmt: skip
    if json_path:
        write_json(json_path, result)
        print(f"wrote {json_path}")
    return result
