"""The command line as a user drives it: `facerecon extract` on a phantom, and the bad-input battery."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facerecon.cli import main
from facerecon.cli.progress import TerminalProgress
from facerecon.volume.formats import write_metaimage
from facerecon.volume.mesh import read_ply


def _png_pixels(path: Path) -> np.ndarray:
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkIOImage import vtkPNGReader

    reader = vtkPNGReader()
    reader.SetFileName(str(path))
    reader.Update()
    img = reader.GetOutput()
    w, h, _ = img.GetDimensions()
    return numpy_support.vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, -1)


@pytest.fixture(scope="module")
def phantom_mha(tmp_path_factory, small_phantom) -> Path:
    path = tmp_path_factory.mktemp("input") / "phantom.mha"
    write_metaimage(small_phantom.volume, path)
    return path


def test_extract_writes_surfaces_record_and_preview(tmp_path, phantom_mha, small_phantom, capsys):
    out = tmp_path / "out"
    rc = main(["extract", str(phantom_mha), "--out", str(out), "--triangles", "20000"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["extract.json", "preview.png", "registration.npz", "skin.ply",
                                                       "skull.ply"]
    record = json.loads((out / "extract.json").read_text())
    assert record["input"]["sha256"] == hashlib.sha256(phantom_mha.read_bytes()).hexdigest()
    assert record["thresholds"]["skin_method"].startswith("histogram")
    assert record["skin"]["pieces_kept"] == 1 and record["skin"]["triangles"] <= 20000
    assert record["volume"]["frame"] == "LPS" and record["parameters"]["target_triangles"] == 20000
    assert {"load", "surfaces", "total"} <= set(record["timings_s"])
    skin = read_ply(out / "skin.ply")
    # Vertices are in the CT's LPS mm: they lie on the phantom's analytic skin (0.5 voxel, as in test_surfaces).
    assert np.abs(small_phantom.skin.distance(skin.vertices)).max() < 0.5 * small_phantom.volume.spacing.min()
    pixels = _png_pixels(out / "preview.png")
    assert pixels.shape[0] > 300 and pixels.shape[1] > 600
    # Not blank: the skull and skin cover a good part of both views with many distinct shades.
    background = pixels[2, pixels.shape[1] // 2]
    covered = np.any(pixels[..., :3] != background[:3], axis=-1).mean()
    assert 0.05 < covered < 0.9, covered
    assert "skin" in capsys.readouterr().out


def _run_bad(args: list[str], capsys) -> str:
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("facerecon: error: ")
    assert "Traceback" not in err
    return lines[0]


def _write_series(volume, folder: Path, **kw) -> list[Path]:
    from facerecon.volume.dicom import write_dicom_series

    folder.mkdir(parents=True, exist_ok=True)
    return write_dicom_series(volume, folder, **kw)


def _case_missing(tmp: Path, ph) -> tuple[Path, str]:
    return tmp / "nowhere", "no such file"


def _case_empty(tmp: Path, ph) -> tuple[Path, str]:
    (tmp / "empty").mkdir()
    return tmp / "empty", "empty"


def _case_not_dicom(tmp: Path, ph) -> tuple[Path, str]:
    d = tmp / "notes"
    d.mkdir()
    for n in range(3):
        (d / f"note{n}.txt").write_text("not an image\n")
    return d, "no DICOM"


def _case_mr(tmp: Path, ph) -> tuple[Path, str]:
    _write_series(ph.volume, tmp / "mr", modality="MR")
    return tmp / "mr", "MR"


def _case_truncated_dicom(tmp: Path, ph) -> tuple[Path, str]:
    files = _write_series(ph.volume, tmp / "cut")
    victim = sorted(files)[len(files) // 2]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    return tmp / "cut", victim.name


def _case_mixed(tmp: Path, ph) -> tuple[Path, str]:
    from pydicom.uid import generate_uid

    uid = generate_uid()
    _write_series(ph.volume, tmp / "mixed", series_uid=uid)
    small = ph.volume.with_values(ph.volume.hu)  # same grid...
    cropped = type(small)(small.hu[:, :-3, :], small.spacing, small.origin, small.direction)  # ...fewer rows
    from facerecon.volume.dicom import write_dicom_series

    other = tmp / "mixed_b"
    other.mkdir()
    files = write_dicom_series(cropped, other, series_uid=uid)
    shutil.move(str(sorted(files)[0]), str(tmp / "mixed" / "odd.dcm"))
    return tmp / "mixed", "mixed"


def _case_truncated_mha(tmp: Path, ph) -> tuple[Path, str]:
    path = tmp / "cut.mha"
    write_metaimage(ph.volume, path, compress=False)
    path.write_bytes(path.read_bytes()[:-1000])
    return path, "cut.mha"


def _case_unknown_suffix(tmp: Path, ph) -> tuple[Path, str]:
    path = tmp / "head.xyz"
    path.write_text("hello")
    return path, "not a recognised"


BAD_CASES = [_case_missing, _case_empty, _case_not_dicom, _case_mr, _case_truncated_dicom, _case_mixed,
             _case_truncated_mha, _case_unknown_suffix]  # fmt: skip


@pytest.mark.parametrize("case", BAD_CASES, ids=lambda c: c.__name__[6:])
def test_bad_input_one_line_and_nothing_written(case, tmp_path, small_phantom, capsys):
    bad, expected = case(tmp_path, small_phantom)
    out = tmp_path / "out"
    out.mkdir()
    earlier = out / "skin.ply"
    earlier.write_bytes(b"an earlier result that must survive")
    line = _run_bad(["extract", str(bad), "--out", str(out)], capsys)
    assert expected.lower() in line.lower(), line
    assert str(bad.name) in line or str(bad) in line, line
    assert sorted(p.name for p in out.iterdir()) == ["skin.ply"]
    assert earlier.read_bytes() == b"an earlier result that must survive"


def test_threshold_outside_data_is_one_line(tmp_path, phantom_mha, capsys):
    line = _run_bad(["extract", str(phantom_mha), "--out", str(tmp_path / "o"), "--skin-hu", "-5000"], capsys)
    assert "outside the data range" in line


def test_progress_draws_only_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        p = TerminalProgress("extract", stream)
        p(0.5, "halfway")
        p.done()
    assert "50%" in tty.getvalue() and "halfway" in tty.getvalue()
    assert pipe.getvalue() == ""


@pytest.mark.slow
@pytest.mark.installed
def test_demo_runs_from_the_installed_package(tmp_path):
    """The README's main job: the console script finds the bundled sample through the package."""
    exe = Path(sys.executable).with_name("facerecon")
    proc = subprocess.run([str(exe), "demo", "--out", str(tmp_path / "demo")], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tmp_path / "demo" / "extract" / "extract.json").read_text())
    assert record["input"]["path"].endswith("vhf_head_1mm.mha")
    # Quadric decimation stops within a few triangles of the target; the bone's triangles are shared by the skull
    # proper and the cervical spine told apart from it.
    iso = record["skull"]["isolation"]
    assert 199_000 <= record["skin"]["triangles"] <= 200_000
    assert 199_000 <= iso["triangles_kept"] + iso["triangles_other"] <= 200_000
    assert record["skull"]["triangles"] == iso["triangles_kept"] and iso["triangles_other"] > 10_000
    assert -550 < record["thresholds"]["skin_hu"] < -350 and 300 < record["thresholds"]["bone_hu"] < 500
    recon = json.loads((tmp_path / "demo" / "reconstruct" / "reconstruction.json").read_text())
    # No clicks: the landmarks were placed automatically, and the record carries their confidences.
    assert recon["landmarks_file"]["automatic"] is True and len(recon["landmarks_file"]["confidence"]) == 38
    assert "versus the true skin" in proc.stdout and "% within 2.5 mm" in proc.stdout
    assert "automatic landmarks" in proc.stdout
    for name in ("report.html", "landmarks.png", "guides.json", "skull_landmarks.mrk.json"):
        assert (tmp_path / "demo" / "reconstruct" / name).is_file(), name
    # The demo's figures, pinned to the values recorded for this sample (since the skull was told from the spine,
    # the skin from what lies outside the body and the bone level taken from the head's histogram, 414.0 HU
    # against 413.3: the bone surface is made and decimated anew, which moves some landmarks by up to 1.6 mm and
    # the headline from 25.57 % to 25.47 %; the headline moves by a point or two with such changes). Since the
    # detector constructs the orbit margins, porions, mastoids, gonions, lateral orbit and malar points by their
    # definitions (within 0.5 mm of the sample's reference at the orbits, where the registration was 1-3 mm off),
    # the headline is 23.5 % (25.47 before; 23.9 % with the reference landmarks themselves) and mean |d| 7.05 mm
    # (7.25 before): on this head the definitions with this table give a slightly thinner face than the drifted
    # points did. Since the midline rules construct rhinion, A point, supradentale and supraglabella too and the
    # orbitale is the middle of its margin's lowest stretch: 23.76 % and mean |d| 6.84 mm (the body keeping the
    # face's features beyond its core's reach leaves this face as it was). The chain is deterministic on a
    # machine; across CPUs and BLAS builds float rounding moves the decimated meshes' distances by far less than
    # 1e-3 mm, and rounding the landmarks to 1e-5 mm moved the headline by 0.02 point. A regression of one point fails.
    # Since the nose tip's default rule is Rynn et al. 2010 (was Krogman's): 24.17 % (23.76), 49.44 % within 5 mm
    # (48.6), mean |d| 6.787 mm (6.837), the true skin to the reconstruction 21.96 % (21.07). Since the
    # infradentale is the lower incisors' cemento-enamel junction found in the CT (4.3 mm from the registration's
    # point): 24.36 %, 49.74 %, 6.76 mm, 22.19 %; the record's own figure 21.4 % (21.1). Since a skull normal more
    # than 45° from the reference skull's direction gives way to it when that points further out (here only at
    # sd, whose normal pointed 53° down; the normal table's thinner face there): 24.10 %, 48.83 %, 6.83 mm,
    # 21.87 %, the record's 20.9 % (with the obese table, the right one for this cadaver, 45.9 -> 46.7 %). Since
    # each landmark's skin partner is where its depth ray first leaves the warped template (features apart), which
    # undoes the folds deep crossing targets lay over the rays: 24.43 %, 48.96 %, 6.79 mm, 22.19 %, the record's
    # 21.3 % (no supra M2 target lies inside the skull's hull here: none left out).
    m = json.loads((tmp_path / "demo" / "reconstruct" / "metrics.json").read_text())
    assert m["within_2_5mm_pct"] == pytest.approx(24.43, abs=0.3)
    assert m["within_5mm_pct"] == pytest.approx(48.96, abs=0.3)
    assert m["mean_abs_mm"] == pytest.approx(6.79, abs=0.05)
    assert m["truth_to_reconstruction"]["within_2_5mm_pct"] == pytest.approx(22.19, abs=0.3)
    assert recon["versus_true_skin"]["within_2_5mm_pct"] == pytest.approx(21.3, abs=0.3)


def test_preview_records_its_provenance(tmp_path, phantom_mha):
    out = tmp_path / "out"
    assert main(["extract", str(phantom_mha), "--out", str(out), "--triangles", "5000"]) == 0
    data = (out / "preview.png").read_bytes()
    sha = hashlib.sha256(phantom_mha.read_bytes()).hexdigest()
    assert b"tEXtSoftware\x00facerecon extract" in data and sha.encode() in data


def test_names_with_accents_cjk_and_spaces_work_in_an_ascii_locale(tmp_path, phantom_mha):
    """As in CI (LANG=C, no UTF-8 mode): a path the locale cannot decode is kept as bytes by Python and must not
    break any output (PLY headers, PNG text, JSON, the terminal); messages show the name readably."""
    import os
    import shutil

    src = tmp_path / "Schädel 頭.mha"
    shutil.copy(phantom_mha, src)
    out = tmp_path / "out é"
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONIOENCODING": "ascii"}
    exe = Path(sys.executable).with_name("facerecon")
    proc = subprocess.run([str(exe), "extract", str(src), "--out", str(out), "--triangles", "5000"], env=env,
                          capture_output=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode("utf-8", "replace")
    assert {p.name for p in out.iterdir()} >= {"skin.ply", "skull.ply", "extract.json", "preview.png"}
    record = json.loads((out / "extract.json").read_text())
    assert record["input"]["path"].endswith("Schädel 頭.mha")
    missing = tmp_path / "nicht da ü.mha"
    proc = subprocess.run([str(exe), "extract", str(missing), "--out", str(out)], env=env, capture_output=True,
                          timeout=60)  # fmt: skip
    line = proc.stderr.decode("ascii").strip()
    assert proc.returncode == 2 and len(line.splitlines()) == 1 and "nicht da" in line, line


def test_undecodable_file_names_inside_a_dicom_folder_work_in_an_ascii_locale(tmp_path, small_phantom):
    """A slice whose file name is not UTF-8 (bytes from another system's encoding) is read like the others, and a
    stray file with such a name that is not DICOM is skipped and reported readably, in an ASCII locale."""
    import os

    from facerecon.volume.dicom import write_dicom_series

    folder = tmp_path / "series"
    files = write_dicom_series(small_phantom.volume, folder)
    os.rename(files[3], os.fsencode(folder) + b"/Sch\xe4del_\xff.dcm")  # Latin-1 bytes: not UTF-8
    (Path(os.fsdecode(os.fsencode(folder) + b"/notiz_\xfc.txt"))).write_bytes(b"not a DICOM file")
    out = tmp_path / "out"
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONIOENCODING": "ascii"}
    exe = Path(sys.executable).with_name("facerecon")
    proc = subprocess.run([str(exe), "extract", str(folder), "--out", str(out), "--no-preview"], env=env,
                          capture_output=True, timeout=300)  # fmt: skip
    err = proc.stderr.decode("ascii")  # nothing the terminal cannot show
    assert proc.returncode == 0, err
    record = json.loads((out / "extract.json").read_text(encoding="utf-8"))
    assert record["volume"]["shape_ijk"][2] == len(files)  # every slice, the renamed one too
    assert "notiz_" in proc.stdout.decode("ascii") + err  # the stray file is reported, its name shown


@pytest.mark.parametrize("command", ["extract", "landmarks", "reconstruct"])
def test_an_output_that_is_a_file_is_found_before_the_computation(tmp_path, phantom_mha, capsys, monkeypatch,
                                                                  command):  # fmt: skip
    from facerecon.session import steps

    def never(*a, **k):
        raise AssertionError("the CT was read although the output cannot be written")

    monkeypatch.setattr(steps, "load_volume", never)
    out = tmp_path / "taken"
    out.write_text("a file the user had")
    rc = main([command, str(phantom_mha), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [f"facerecon: error: {out}: cannot write: it exists and is not a folder"], err
    assert out.read_text() == "a file the user had"
