"""`facerecon validate`: the whole pipeline over many CTs, one row per case and a summary, in parallel.

A case with a landmark file (``--landmarks-dir``) uses it; every other case is fully automatic (landmarks placed
by :mod:`facerecon.fitting.autolandmarks`, their undefined and low-confidence ones listed in its row).

Cases run in worker processes (``--workers``) or on an existing dask.distributed cluster (``--scheduler``). A
case that fails becomes a row with its error; it never stops the others.
"""

from __future__ import annotations

import csv
import io
import multiprocessing
import os
import statistics
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facerecon.fitting.tables import VALIDATION_ONLY
from facerecon.session import FaceReconError
from facerecon.session.provenance import environment, write_json
from facerecon.volume.files import atomic_write_bytes, check_writable_folder, result_set

COLUMNS = ("case", "status", "within_2_5mm_pct", "within_5mm_pct", "mean_abs_mm", "mean_signed_mm", "rms_mm",
           "median_abs_mm", "p95_abs_mm", "hausdorff_mm", "truth_within_2_5mm_pct", "table_within_2_5mm_pct",
           "landmarks", "undefined_landmarks", "low_confidence_landmarks", "seconds", "input", "error")  # fmt: skip
SUMMARY_FILES = ("cases.csv", "summary.json")
SUMMARY_KEYS = ("within_2_5mm_pct", "within_5mm_pct", "mean_abs_mm", "mean_signed_mm", "rms_mm", "hausdorff_mm")


class ValidateError(FaceReconError, ValueError):
    """Inputs `validate` cannot run on (no input, a missing one, two with one name, no dask)."""


@dataclass(frozen=True)
class Case:
    name: str
    input: Path
    landmarks: Path | None
    guides: Path | None


def case_name(path: Path) -> str:
    name = path.name
    for suffix in (".nii.gz", ".mha", ".mhd", ".nrrd", ".nhdr", ".nii", ".dcm"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def discover_cases(inputs: list[Path], landmarks_dir: Path | None) -> list[Case]:
    """One case per input; landmarks ``<case>.mrk.json`` and guides ``<case>.guides.json`` from `landmarks_dir`."""
    cases, seen = [], set()
    for path in inputs:
        name = case_name(path)
        if name in seen:
            raise ValidateError(f"{path}: two inputs share the case name {name!r}; rename one")
        seen.add(name)
        lm = landmarks_dir / f"{name}.mrk.json" if landmarks_dir else None
        gd = landmarks_dir / f"{name}.guides.json" if landmarks_dir else None
        cases.append(Case(name, path, lm if lm and lm.is_file() else None, gd if gd and gd.is_file() else None))
    return cases


def run_case(case: Case, out_dir: str, sex: str, build: str, table: str = "rhine1984",
             depths_from_ct: bool = False, face_model: str = "none") -> dict[str, Any]:  # fmt: skip
    """Reconstruct and evaluate one case into ``out_dir/<case>`` (one session case: the CT is read and segmented
    once); a row for the table (errors included). With `depths_from_ct` (validation only) the fit uses the depths
    measured on the case's own skin and the row also gives the table's fit beside it (`table_within_2_5mm_pct`)."""
    from facerecon import jobs
    from facerecon.session import Case as SessionCase
    from facerecon.session import FitChoice, TableChoice

    t0 = time.perf_counter()
    row: dict[str, Any] = {"case": case.name, "input": str(case.input),
                           "landmarks": "file" if case.landmarks else "automatic"}  # fmt: skip
    folder = Path(out_dir) / case.name
    try:
        session = SessionCase.open(case.input, table=TableChoice(table=table, sex=sex, build=build),
                                   fit=FitChoice(depths_from_ct=depths_from_ct, face_model=face_model))  # fmt: skip
        record = jobs.reconstruct(session, folder, landmarks_file=case.landmarks, guides_file=case.guides,
                                  preview=False)  # fmt: skip
        source = record["landmarks_file"]
        if source.get("automatic"):
            row["undefined_landmarks"] = " ".join(source["undefined"])
            row["low_confidence_landmarks"] = " ".join(source["low_confidence"])
        m, report = jobs.evaluate(session, folder, record=record)
        if report.pdf_problem:
            row["error"] = report.pdf_problem
        row.update({k: m[k] for k in SUMMARY_KEYS + ("median_abs_mm", "p95_abs_mm")})
        row["truth_within_2_5mm_pct"] = m["truth_to_reconstruction"]["within_2_5mm_pct"]
        if "decomposition" in m:
            row["table_within_2_5mm_pct"] = m["decomposition"]["face"]["table"]["within_2_5mm_pct"]
        row["status"] = "ok"
    except (FaceReconError, ValueError, RuntimeError, OSError) as exc:  # user-facing errors: one line
        row.update(status="error", error=str(exc).splitlines()[0])
    except Exception as exc:  # a bug: keep the case's traceback for the report, go on with the others
        row.update(status="error", error=f"{type(exc).__name__}: {exc} | {traceback.format_exc(limit=3)!r}")
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


def _table(rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in sorted(rows, key=lambda r: r["case"]):
        w.writerow(row)
    return buf.getvalue().encode("utf-8")


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r.get("status") == "ok"]
    out: dict[str, Any] = {"cases": len(rows), "ok": len(ok), "failed": [
        {"case": r["case"], "error": r.get("error", "")} for r in rows if r.get("status") != "ok"]}  # fmt: skip
    for key in SUMMARY_KEYS:
        values = [float(r[key]) for r in ok]
        if values:
            out[key] = {"mean": round(statistics.fmean(values), 3), "median": round(statistics.median(values), 3),
                        "min": round(min(values), 3), "max": round(max(values), 3)}  # fmt: skip
    return out


def run_validate(inputs: list[Path], out: Path, *, landmarks_dir: Path | None = None, sex: str = "F",
                 build: str = "normal", table: str = "rhine1984", depths_from_ct: bool = False,
                 face_model: str = "none",
                 workers: int | None = None, scheduler: str | None = None,
                 progress=None) -> dict[str, Any]:  # fmt: skip
    """Run every case; write ``cases.csv`` and ``summary.json`` into `out`; return the summary."""
    if not inputs:
        raise ValidateError("validate needs at least one INPUT")
    missing = [p for p in inputs if not p.exists()]
    if missing:
        raise ValidateError(f"{missing[0]}: no such file or folder")
    cases = discover_cases(inputs, landmarks_dir)
    check_writable_folder(out)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []

    def done(row: dict[str, Any]) -> None:
        rows.append(row)
        if progress:
            progress(len(rows) / len(cases), f"{row['case']}: {row['status']} ({len(rows)}/{len(cases)})")

    if scheduler:
        try:
            from distributed import Client
            from distributed import as_completed as dask_completed
        except ImportError:
            raise ValidateError("--scheduler needs dask.distributed: pip install 'facerecon[cluster]'") from None
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ValidateError(f"{scheduler}: cannot reach the dask scheduler ({exc})") from None
        with client:
            futures = [client.submit(run_case, c, str(out), sex, build, table, depths_from_ct, face_model,
                                     pure=False)
                       for c in cases]  # fmt: skip
            for fut in dask_completed(futures):
                done(fut.result())
        how = f"dask scheduler {scheduler}"
    else:
        n = workers or max(1, min(len(cases), os.cpu_count() or 1))
        # Fresh interpreters ("spawn"): a forked child would inherit the parent's X/GL connection and VTK or
        # Embree threads, and can hang on them.
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run_case, c, str(out), sex, build, table, depths_from_ct, face_model) for c in cases]
            for fut in as_completed(futures):
                done(fut.result())
        how = f"{n} worker process(es)"
    summary = {**summarise(rows), "parallel": how, "seconds": round(time.perf_counter() - t0, 2),
               "parameters": {"table": table, "sex": sex, "build": build, "landmarks_dir": str(landmarks_dir or ""),
                              "depths_from_ct": depths_from_ct, "face_model": face_model},
               **({"validation_only": VALIDATION_ONLY} if depths_from_ct else {}),
               "environment": environment()}  # fmt: skip
    with result_set(out, replaces=SUMMARY_FILES) as staged:  # the table and its summary as one set
        atomic_write_bytes(staged / "cases.csv", [_table(rows)])
        write_json(staged / "summary.json", summary)
    return summary
