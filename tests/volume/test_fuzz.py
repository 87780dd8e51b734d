"""A seeded fuzz battery of damaged inputs: mutated DICOM headers and broken MetaImage, NRRD and NIfTI files, each
small. Every one must either load as a sane volume or fail with one `VolumeError` naming a file (the command line
prints it as one line `facerecon: error: PATH: ...`): never another exception, never a hang, never a volume with
impossible geometry. The seed is fixed, so a failure reproduces; the mutations are listed in the test ids."""

from __future__ import annotations

import faulthandler
import warnings
from pathlib import Path

import numpy as np
import pydicom
import pytest

from facerecon.cli import main
from facerecon.volume import Volume, VolumeError
from facerecon.volume.dicom import write_dicom_series
from facerecon.volume.formats import write_metaimage, write_nifti, write_nrrd
from facerecon.volume.io import load_volume

RNG = np.random.default_rng(20261217)

DICOM_MUTATIONS = {
    "Rows": [0, 1, 7, 65535],
    "Columns": [0, 1, 9, 65535],
    "PixelSpacing": ["0\\0", "-1\\1", "1e-30\\1e-30", "nan\\1", "abc", "1", "1e30\\1e30", ""],
    "ImagePositionPatient": ["nan\\0\\0", "1\\2", "", "inf\\0\\0", "a\\b\\c"],
    "ImageOrientationPatient": ["0\\0\\0\\0\\0\\0", "1\\0\\0\\1\\0\\0", "1\\0\\0\\0\\1", "x\\0\\0\\0\\1\\0",
                                "1\\1\\0\\0\\1\\0"],
    "RescaleSlope": ["0", "nan", "inf", "abc", "-1e300"],
    "RescaleIntercept": ["x", "nan", "1e308"],
    "BitsAllocated": [8, 32, 12, 1],
    "BitsStored": [17, 0],
    "PixelRepresentation": [2],
    "SamplesPerPixel": [3, 0],
    "NumberOfFrames": ["0", "-3", "x", "5"],
    "Modality": ["MR", ""],
    "SeriesInstanceUID": ["", "1.2.3"],
    "SliceThickness": ["0", "-5", "nan"],
}  # fmt: skip


def _dicom_cases() -> list[tuple[str, str, object, str]]:
    cases = []
    for keyword, values in DICOM_MUTATIONS.items():
        for v in values:
            cases.append((keyword, "every" if RNG.random() < 0.6 else "one", v, f"{keyword}={v!r}"))
    for extra in ("truncate_pixels", "truncate_header", "garbage_after_preamble", "empty_file", "swap_ts"):
        cases.append((extra, "one", None, extra))
    return cases


def _phantom() -> Volume:
    kk, jj, ii = np.meshgrid(np.arange(10), np.arange(12), np.arange(14), indexing="ij")
    r = np.sqrt((ii - 6.5) ** 2 + (jj - 5.5) ** 2 + ((kk - 4.5) * 1.3) ** 2)
    hu = np.where(r < 4, 1200, np.where(r < 5.5, 40, -1000)).astype(np.int16)
    return Volume(hu, (1.1, 0.9, 1.6), (-8.0, -6.0, 30.0), np.eye(3))


def _check(outcome: Volume | VolumeError, root: Path) -> None:
    if isinstance(outcome, VolumeError):
        text = str(outcome)
        assert "\n" not in text and outcome.path is not None, text
        assert str(outcome.path).startswith(str(root)), text  # names the file (or folder) that is wrong
        return
    v = outcome
    assert v.hu.ndim == 3 and min(v.hu.shape) >= 1
    assert np.all(np.isfinite(v.spacing)) and np.all(v.spacing >= 0.001) and np.all(v.spacing <= 100)
    assert np.allclose(v.direction.T @ v.direction, np.eye(3), atol=1e-4)
    assert np.all(np.isfinite(v.origin))


@pytest.fixture(autouse=True)
def write_what_pydicom_would_refuse(monkeypatch):
    """Let pydicom write invalid values ("nan" in a DS, letters in an IS): that is the damage under test."""
    from pydicom import config

    monkeypatch.setattr(config.settings, "writing_validation_mode", config.IGNORE)
    monkeypatch.setattr(config.settings, "reading_validation_mode", config.IGNORE)


def _set_element(f: Path, keyword: str, value: object) -> None:
    """Give the element `value` in file `f`; a value pydicom refuses to write (letters in a DS or IS) is written
    as a number of the same length and then replaced in the file's bytes, as a damaged file would have it."""
    ds = pydicom.dcmread(f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            setattr(ds, keyword, value)
            ds.save_as(f, enforce_file_format=False)
            return
        except (ValueError, TypeError, OverflowError):
            text = str(value).ljust(10)  # a text of 10 or more characters cannot occur by chance elsewhere
            stand_in = "1357913579135791"[: len(text)]
            setattr(ds, keyword, stand_in)
            ds.save_as(f, enforce_file_format=False)
    raw = f.read_bytes()
    assert raw.count(stand_in.encode()) == 1
    f.write_bytes(raw.replace(stand_in.encode(), text.encode()))


@pytest.fixture
def no_hang():
    faulthandler.dump_traceback_later(60, exit=True)  # a read that blocks fails the run instead of hanging CI
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.mark.parametrize(("keyword", "where", "value", "label"), _dicom_cases(), ids=[c[3] for c in _dicom_cases()])
def test_mutated_dicom_headers_load_sanely_or_fail_in_one_line(tmp_path, no_hang, keyword, where, value, label):
    files = write_dicom_series(_phantom(), tmp_path / "s")
    targets = files if where == "every" else [files[len(files) // 2]]
    for f in targets:
        if keyword == "truncate_pixels":
            f.write_bytes(f.read_bytes()[:-57])
        elif keyword == "truncate_header":
            f.write_bytes(f.read_bytes()[:300])
        elif keyword == "garbage_after_preamble":
            f.write_bytes(f.read_bytes()[:132] + bytes(RNG.integers(0, 256, 200, dtype=np.uint8)))
        elif keyword == "empty_file":
            f.write_bytes(b"")
        elif keyword == "swap_ts":  # RLE lossless (an UID of the same length), but the data stay raw
            raw = f.read_bytes()
            for uid in (b"1.2.840.10008.1.2.1\x00", b"1.2.840.10008.1.2\x00\x00"):
                raw = raw.replace(uid, b"1.2.840.10008.1.2.5\x00"[: len(uid)], 1)
            f.write_bytes(raw)
        else:
            _set_element(f, keyword, value)
    try:
        outcome = load_volume(tmp_path / "s")
    except VolumeError as exc:
        outcome = exc
    _check(outcome, tmp_path)


def _volume_files(tmp_path: Path) -> dict[str, Path]:
    vol = _phantom()
    return {"mha": write_metaimage(vol, tmp_path / "v.mha", compress=False),
            "nrrd": write_nrrd(vol, tmp_path / "v.nrrd", encoding="raw"),
            "nii": write_nifti(vol, tmp_path / "v.nii")}  # fmt: skip


HEADER_EDITS = {
    "mha": [("DimSize = 14 12 10", v) for v in ("DimSize = 0 12 10", "DimSize = a b c", "DimSize = 14 12",
                                               "DimSize = 99999 99999 99999", "DimSize = 14 12 9",
                                               "DimSize = 14 12 11")]
    + [("ElementType = MET_SHORT", v) for v in ("ElementType = MET_WHATEVER", "ElementType = MET_DOUBLE",
                                               "ElementType = MET_UCHAR")]
    + [("ElementSpacing = ", "ElementSpacing = nan "), ("ElementSpacing = ", "ElementSpacing = -"),
       ("NDims = 3", "NDims = 2"), ("NDims = 3", "NDims = x"), ("Offset = ", "Offset = inf "),
       ("TransformMatrix = ", "TransformMatrix = 2 "), ("ElementDataFile = LOCAL", "ElementDataFile = nowhere.raw"),
       ("BinaryData = True", "BinaryData = False"), ("CompressedData = False", "CompressedData = True")],
    "nrrd": [("sizes: 14 12 10", v) for v in ("sizes: 0 12 10", "sizes: 14 12", "sizes: 14 12 9",
                                              "sizes: 14 12 11", "sizes: x y z")]
    + [("type: short", "type: quad"), ("type: short", "type: nonsense"), ("encoding: raw", "encoding: gzip"),
       ("encoding: raw", "encoding: txt"), ("dimension: 3", "dimension: 4"),
       ("space directions: (", "space directions: (nan"),
       ("space: left-posterior-superior", "space: nowhere"), ("endian: little", "endian: middle")],
}  # fmt: skip
NIFTI_BYTES = [(40, "<h", v) for v in (0, 2, 7, -1)] + [(42, "<h", v) for v in (0, -5)] \
    + [(70, "<h", v) for v in (0, 3, 999)] + [(72, "<h", v) for v in (0, 7, 33)] \
    + [(80, "<f", v) for v in (0.0, float("nan"), -1.0, 1e-30)] + [(108, "<f", v) for v in (0.0, 7.0, 1e9, -352.0)] \
    + [(252, "<h", v) for v in (99,)] + [(254, "<h", v) for v in (1, 99)]  # fmt: skip


def _volume_cases():
    cases = [("mha", a, b) for a, b in HEADER_EDITS["mha"]] + [("nrrd", a, b) for a, b in HEADER_EDITS["nrrd"]]
    cases += [("nii", f"byte {off}", (off, fmt, v)) for off, fmt, v in NIFTI_BYTES]
    cases += [(kind, "truncate", None) for kind in ("mha", "nrrd", "nii")]
    cases += [(kind, "random bytes", None) for kind in ("mha", "nrrd", "nii")]
    return cases


@pytest.mark.parametrize(("kind", "find", "change"), _volume_cases(),
                         ids=[f"{k}:{f}->{c}" for k, f, c in _volume_cases()])  # fmt: skip
def test_broken_volume_files_load_sanely_or_fail_in_one_line(tmp_path, no_hang, kind, find, change):
    path = _volume_files(tmp_path)[kind]
    data = path.read_bytes()
    if find == "truncate":
        path.write_bytes(data[: int(len(data) * 0.7)])
    elif find == "random bytes":
        raw = bytearray(data)
        for pos in RNG.integers(0, min(len(raw), 400), 12):
            raw[pos] = int(RNG.integers(0, 256))
        path.write_bytes(bytes(raw))
    elif kind == "nii":
        off, fmt, v = change
        raw = bytearray(data)
        raw[off:off + np.dtype(fmt).itemsize] = np.array([v], dtype=fmt).tobytes()
        path.write_bytes(bytes(raw))
    else:
        head_end = data.find(b"\n\n") if kind == "nrrd" else data.find(b"ElementDataFile")
        head_end = data.index(b"\n", head_end) + 1 if kind == "mha" else head_end
        head, body = data[:head_end].decode("latin-1"), data[head_end:]
        if find not in head:
            pytest.skip(f"the writer's header has no {find!r}")
        path.write_bytes(head.replace(find, change, 1).encode("latin-1") + body)
    try:
        outcome = load_volume(path)
    except VolumeError as exc:
        outcome = exc
    _check(outcome, tmp_path)


def test_the_command_line_prints_such_failures_as_one_line_and_writes_nothing(tmp_path, capsys):
    files = write_dicom_series(_phantom(), tmp_path / "s")
    ds = pydicom.dcmread(files[2])
    ds.PixelSpacing = [0, 0]
    ds.save_as(files[2], enforce_file_format=True)
    out = tmp_path / "out"
    assert main(["extract", str(tmp_path / "s"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"facerecon: error: {files[2]}: PixelSpacing"), err
    assert not out.exists() or not any(out.iterdir())
