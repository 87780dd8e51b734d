"""`facerecon validate`: many cases in parallel (processes, or a dask cluster), one row each, failures kept."""

from __future__ import annotations

import csv
import json
import shutil

import pytest

from facerecon.cli import main
from facerecon.cli.validate import run_validate
from facerecon.resources import resource_path

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    root = tmp_path_factory.mktemp("cases")
    lm = root / "landmarks"
    lm.mkdir()
    for name in ("caseA", "caseB"):
        shutil.copy(SAMPLE / "vhf_head_1mm.mha", root / f"{name}.mha")
    shutil.copy(SAMPLE / "skull_landmarks.mrk.json", lm / "caseA.mrk.json")
    shutil.copy(SAMPLE / "guides.json", lm / "caseA.guides.json")
    # caseB has no landmark file: it runs fully automatically. caseC is not a CT: it must fail alone, clearly.
    (root / "caseC.mha").write_text("not a MetaImage header\n")
    return root, lm


def test_processes_one_row_per_case_and_failures_kept(cases, tmp_path, capsys):
    root, lm = cases
    out = tmp_path / "val"
    rc = main(["validate", str(root / "caseA.mha"), str(root / "caseB.mha"), str(root / "caseC.mha"),
               "--out", str(out), "--landmarks-dir", str(lm), "--workers", "2"])  # fmt: skip
    assert rc == 0
    with (out / "cases.csv").open() as fh:
        rows = {r["case"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"caseA", "caseB", "caseC"}
    # Each case's figures pinned to the values recorded for the sample (reference landmarks: 22.99 % of the face
    # within 2.5 mm, mean |d| 7.377 mm; automatic landmarks: 22.71 %, 7.346 mm; Rhine & Moore F normal; before the
    # gonions were re-placed by the bisector from the tangents' intersection and the detector's rules constructed
    # the orbit margins, porions, mastoids, gonions and cheek points: 22.96 %, 7.619 and 24.96 %, 7.625; before the
    # skull was told from the spine, the bone level taken from the head and the folds let go: 23.01 %, 8.561 and
    # 24.07 %, 8.702). Float
    # rounding across CPUs and BLAS builds moves them by hundredths (rounding the landmarks to 1e-5 mm moved the
    # headline by 0.02 point); a regression of one point fails.
    assert rows["caseA"]["status"] == "ok" and rows["caseA"]["landmarks"] == "file"
    # Since the nose tip's default is Rynn et al.'s rule: 23.77 %, 7.309 mm (22.99 %, 7.377 mm with Krogman's).
    # Since the skin partners are where the depth rays first leave the warped template and the supra M2 targets
    # that lie in the mouth are left out: 24.75 %, 7.006 mm.
    assert float(rows["caseA"]["within_2_5mm_pct"]) == pytest.approx(24.75, abs=0.3)
    assert float(rows["caseA"]["mean_abs_mm"]) == pytest.approx(7.006, abs=0.05)
    # The same CT without a landmark file: the full automatic pipeline, its landmark caveats in the row.
    assert rows["caseB"]["status"] == "ok" and rows["caseB"]["landmarks"] == "automatic"
    # Before the skin partners on the rays 23.07 %, 7.298 mm (Krogman's nose tip: 22.71 %, 7.346 mm).
    assert float(rows["caseB"]["within_2_5mm_pct"]) == pytest.approx(23.90, abs=0.3)
    assert float(rows["caseB"]["mean_abs_mm"]) == pytest.approx(7.024, abs=0.05)
    assert rows["caseB"]["undefined_landmarks"] == ""
    assert rows["caseC"]["status"] == "error" and "caseC.mha" in rows["caseC"]["error"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cases"] == 3 and summary["ok"] == 2 and "2 worker" in summary["parallel"]
    mean = (float(rows["caseA"]["within_2_5mm_pct"]) + float(rows["caseB"]["within_2_5mm_pct"])) / 2
    assert summary["within_2_5mm_pct"]["mean"] == pytest.approx(mean, abs=1e-3)
    assert (out / "caseA" / "report.html").is_file() and (out / "caseB" / "report.html").is_file()
    assert (out / "caseA" / "report.pdf").is_file()
    assert (out / "caseB" / "skull_landmarks.mrk.json").is_file()
    assert "2 of 3 cases ok" in capsys.readouterr().out


def test_runs_on_a_dask_cluster(cases, tmp_path):
    from distributed import LocalCluster

    root, lm = cases
    # One in-process worker with one thread: the pipeline's VTK and Embree calls run as in a real worker.
    # The cluster listens on loopback TCP, as an existing scheduler would, so the address path is the real one.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                      protocol="tcp", host="127.0.0.1") as cluster:  # fmt: skip
        summary = run_validate([root / "caseA.mha"], tmp_path / "dask", landmarks_dir=lm,
                               scheduler=cluster.scheduler_address)  # fmt: skip
    assert summary["ok"] == 1 and summary["parallel"].startswith("dask scheduler tcp://127.0.0.1:")
    # The PDF's child process works from a dask worker's thread too.
    assert (tmp_path / "dask" / "caseA" / "report.pdf").read_bytes().startswith(b"%PDF-")


def test_bad_inputs(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "none.mha"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_perfect_depths_over_many_cases_give_both_fits_per_row(cases, tmp_path, capsys):
    """`validate --depths-from-ct` (validation only): each row is the perfect-depth fit and, beside it, the table's
    fit with the same landmarks and choices (the decomposition's face figure); the summary and printout say it."""
    root, lm = cases
    out = tmp_path / "perfect"
    assert main(["validate", str(root / "caseA.mha"), "--out", str(out), "--landmarks-dir", str(lm),
                 "--workers", "1", "--depths-from-ct"]) == 0  # fmt: skip
    assert "VALIDATION ONLY" in capsys.readouterr().out
    with (out / "cases.csv").open() as fh:
        row = next(csv.DictReader(fh))
    assert row["status"] == "ok", row["error"]
    # The table's side is caseA's ordinary row above; perfect depths measured 79.9 % (61.4 % before the skin
    # partners on the rays).
    assert float(row["table_within_2_5mm_pct"]) == pytest.approx(24.75, abs=0.3)
    assert float(row["within_2_5mm_pct"]) > float(row["table_within_2_5mm_pct"]) + 20
    summary = json.loads((out / "summary.json").read_text())
    assert summary["validation_only"].startswith("VALIDATION ONLY") and summary["parameters"]["depths_from_ct"]
