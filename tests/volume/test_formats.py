"""MetaImage, NRRD and NIfTI: one loader battery, format variants, real data, and an invalid-input battery."""

from __future__ import annotations

import bz2
import gzip
import os
import zlib
from collections.abc import Callable
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from facerecon.volume import Volume, VolumeError, formats
from facerecon.volume.errors import OutputError
from facerecon.volume.io import load_volume
from tests.phantoms import head_phantom, rotation

try:  # written in parallel (volume/dicom.py); the battery picks it up as soon as it exists
    from facerecon.volume.dicom import write_dicom_series
except ImportError:
    write_dicom_series = None

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
HEADSQ = DATA / "headsq-quarter"
VHF_MHA = DATA / "vhf-head" / "vhf_head_1mm.mha"

# Geometry tolerances. MetaImage and NRRD headers are written with shortest-round-trip doubles, so they come
# back exactly; DICOM DS strings keep <= 16 characters (~1e-10 mm here). 1e-5 mm / 1e-6 leave room for that
# and for text rounding by other writers while catching any real error (a wrong axis is off by millimetres).
# NIfTI-1 stores the affine as float32: 2**-24 relative of coordinates up to ~350 mm is ~2e-5 mm per term, so
# positions there get 1e-4 mm; unit direction vectors in float32 are good to ~1e-7, within 1e-6 everywhere.
POS_TOL_MM = {"nifti": 1e-4}
DEFAULT_POS_TOL_MM = 1e-5
DIR_TOL = 1e-6


@pytest.fixture(scope="module")
def phantom() -> Volume:
    """A small oblique (non-symmetric rotation), anisotropic int16 head; ~45k voxels."""
    vol = head_phantom(scale=0.4, spacing=(2.0, 1.7, 2.5)).volume
    assert not np.allclose(vol.direction, vol.direction.T)  # a transposed matrix would go unnoticed otherwise
    return vol


def _le_bytes(vol: Volume) -> bytes:
    return vol.hu.astype("<i2").tobytes()


def _nrrd_geometry(vol: Volume, flip: np.ndarray | None = None) -> tuple[str, str]:
    """``space directions`` and ``space origin`` for `vol`, optionally mapped by `flip` (LPS -> frame)."""
    f = np.eye(3) if flip is None else flip
    axes = f @ (vol.direction * vol.spacing)
    origin = f @ vol.origin
    dirs = " ".join("(" + ",".join(repr(float(x)) for x in axes[:, c]) + ")" for c in range(3))
    return dirs, "(" + ",".join(repr(float(x)) for x in origin) + ")"


def _nrrd_header(vol: Volume, *extra: str, type_: str = "short", encoding: str = "raw") -> str:
    dirs, origin = _nrrd_geometry(vol)
    ni, nj, nk = vol.shape_ijk
    lines = [
        "NRRD0004",
        f"type: {type_}",
        "dimension: 3",
        "space: left-posterior-superior",
        f"sizes: {ni} {nj} {nk}",
        f"space directions: {dirs}",
        "endian: little",
        f"encoding: {encoding}",
        f"space origin: {origin}",
        *extra,
    ]
    return "\n".join(lines) + "\n"


def _mha_header(
    vol: Volume, *extra: str, data_file: str = "LOCAL", keys: dict[str, str] | None = None
) -> str:
    ni, nj, nk = vol.shape_ijk
    k = {"offset": "Offset", "spacing": "ElementSpacing", "matrix": "TransformMatrix", **(keys or {})}
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        f"{k['matrix']} = " + " ".join(repr(float(x)) for x in vol.direction.T.ravel()),
        f"{k['offset']} = " + " ".join(repr(float(x)) for x in vol.origin),
        f"{k['spacing']} = " + " ".join(repr(float(x)) for x in vol.spacing),
        f"DimSize = {ni} {nj} {nk}",
        "ElementType = MET_SHORT",
        *extra,
        f"ElementDataFile = {data_file}",
    ]
    return "\n".join(lines) + "\n"


def _assert_same_volume(vol: Volume, ref: Volume, fmt: str) -> None:
    pos_tol = POS_TOL_MM.get(fmt, DEFAULT_POS_TOL_MM)
    assert vol.hu.shape == ref.hu.shape
    assert vol.hu.flags.c_contiguous
    if np.issubdtype(ref.hu.dtype, np.integer):
        assert np.array_equal(vol.hu, ref.hu)  # integer samples must survive exactly
    else:
        np.testing.assert_allclose(vol.hu, ref.hu, rtol=1e-6)
    np.testing.assert_allclose(vol.spacing, ref.spacing, rtol=0, atol=pos_tol)
    np.testing.assert_allclose(vol.origin, ref.origin, rtol=0, atol=pos_tol)
    np.testing.assert_allclose(vol.direction, ref.direction, rtol=0, atol=DIR_TOL)
    # The same voxel lands on the same LPS point, including the far corner where errors add up ...
    n = np.array(ref.shape_ijk) - 1
    ijk = np.array([[0, 0, 0], n, [n[0], 0, 0], [0, n[1], 0], [0, 0, n[2]], n // 2, [3, 5, 7]], dtype=float)
    np.testing.assert_allclose(vol.index_to_lps(ijk), ref.index_to_lps(ijk), rtol=0, atol=pos_tol)
    np.testing.assert_allclose(vol.ijk_to_lps[:3, 3], ref.ijk_to_lps[:3, 3], rtol=0, atol=pos_tol)
    # ... and the point maps back to that voxel, holding the same sample.
    back = vol.lps_to_index(ref.index_to_lps(ijk))
    np.testing.assert_allclose(back, ijk, rtol=0, atol=1e-4)  # 1e-4 mm / >=1.7 mm voxels
    for i, j, k in np.rint(back).astype(int):
        assert vol.hu[k, j, i] == ref.hu[k, j, i]


# -- loader battery --------------------------------------------------------------------------------
def _write_dicom(vol: Volume, tmp: Path) -> Path:
    folder = tmp / "series"
    folder.mkdir()
    write_dicom_series(vol, folder)
    return folder


WRITERS = [
    pytest.param(lambda v, d: formats.write_metaimage(v, d / "head.mha"), "metaimage", id="mha-zlib"),
    pytest.param(
        lambda v, d: formats.write_metaimage(v, d / "head.mha", compress=False), "metaimage", id="mha"
    ),
    pytest.param(
        lambda v, d: formats.write_metaimage(v, d / "head.mhd", compress=False), "metaimage", id="mhd-raw"
    ),
    pytest.param(lambda v, d: formats.write_metaimage(v, d / "head.mhd"), "metaimage", id="mhd-zraw"),
    pytest.param(lambda v, d: formats.write_nrrd(v, d / "head.nrrd"), "nrrd", id="nrrd-gzip"),
    pytest.param(lambda v, d: formats.write_nrrd(v, d / "head.nrrd", encoding="raw"), "nrrd", id="nrrd-raw"),
    pytest.param(lambda v, d: formats.write_nrrd(v, d / "head.nhdr", encoding="raw"), "nrrd", id="nhdr-raw"),
    pytest.param(lambda v, d: formats.write_nrrd(v, d / "head.nhdr"), "nrrd", id="nhdr-gzip"),
    pytest.param(lambda v, d: formats.write_nifti(v, d / "head.nii"), "nifti", id="nii"),
    pytest.param(lambda v, d: formats.write_nifti(v, d / "head.nii.gz"), "nifti", id="nii.gz"),
    pytest.param(
        _write_dicom,
        "dicom",
        id="dicom",
        marks=pytest.mark.skipif(
            write_dicom_series is None,
            reason="facerecon.volume.dicom.write_dicom_series is not importable yet",
        ),
    ),
]


@pytest.mark.parametrize(("write", "fmt"), WRITERS)
def test_loader_battery_round_trip(phantom: Volume, tmp_path: Path, write: Callable, fmt: str) -> None:
    target = write(phantom, tmp_path)
    vol = load_volume(target)
    assert vol.meta["format"] == fmt
    assert vol.meta["source"]
    assert vol.is_hu
    _assert_same_volume(vol, phantom, fmt)
    if fmt != "dicom":
        assert vol.meta["warnings"] == []
        assert (
            sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
        )  # no temp files left


def test_detached_writers_name_their_data_files(phantom: Volume, tmp_path: Path) -> None:
    formats.write_metaimage(phantom, tmp_path / "a.mhd")
    formats.write_metaimage(phantom, tmp_path / "b.mhd", compress=False)
    formats.write_nrrd(phantom, tmp_path / "c.nhdr")
    formats.write_nrrd(phantom, tmp_path / "d.nhdr", encoding="raw")
    assert {p.name for p in tmp_path.iterdir()} == {
        "a.mhd",
        "a.zraw",
        "b.mhd",
        "b.raw",
        "c.nhdr",
        "c.raw.gz",
        "d.nhdr",
        "d.raw",
    }
    assert "ElementDataFile = a.zraw" in (tmp_path / "a.mhd").read_text()
    assert "data file: d.raw" in (tmp_path / "d.nhdr").read_text()
    assert "space: left-posterior-superior" in (tmp_path / "c.nhdr").read_text()


def test_metaimage_transform_matrix_is_column_major(phantom: Volume, tmp_path: Path) -> None:
    """ITK writes TransformMatrix as transformMatrix[c * 3 + r] = D[r, c]: axis i's direction comes first."""
    path = formats.write_metaimage(phantom, tmp_path / "h.mha", compress=False)
    head = path.read_bytes()[:2000].decode("latin-1")
    line = next(s for s in head.splitlines() if s.startswith("TransformMatrix"))
    numbers = np.array([float(t) for t in line.split("=")[1].split()])
    np.testing.assert_array_equal(numbers[:3], phantom.direction[:, 0])
    np.testing.assert_array_equal(numbers.reshape(3, 3).T, phantom.direction)


def test_reads_headers_as_simpleitk_writes_them(tmp_path: Path) -> None:
    """Headers written by SimpleITK 2.5 (ITK 5.4) for one image; both must give ITK's own geometry.

    The image had direction D = [[0, -1, 0], [0, 0, -1], [1, 0, 0]] (rows; column c is axis c), origin
    (1, 2, 3), spacing (0.5, 0.7, 0.9); ITK maps index (1, 0, 0) to (1, 2, 3.5) and wrote
    ``TransformMatrix = 0 0 1 -1 0 0 0 -1 0``, i.e. axis i's direction first (column-major D).
    """
    data = np.arange(4 * 5 * 6, dtype="<i2").tobytes()
    mha = (
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
        "CompressedData = False\n"
        "TransformMatrix = 0 0 1 -1 0 0 0 -1 0\nOffset = 1 2 3\nCenterOfRotation = 0 0 0\n"
        "AnatomicalOrientation = ILP\nElementSpacing = 0.5 0.69999999999999996 0.90000000000000002\n"
        "DimSize = 4 5 6\nElementType = MET_SHORT\nElementDataFile = LOCAL\n"
    )
    nrrd = (
        "NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\n"
        "type: short\ndimension: 3\nspace: left-posterior-superior\nsizes: 4 5 6\n"
        "space directions: (0,0,0.5) (-0.69999999999999996,0,0) (0,-0.90000000000000002,0)\n"
        "kinds: domain domain domain\nendian: little\nencoding: raw\nspace origin: (1,2,3)\n\n"
    )
    (tmp_path / "itk.mha").write_bytes(mha.encode() + data)
    (tmp_path / "itk.nrrd").write_bytes(nrrd.encode() + data)
    expected = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    for name in ("itk.mha", "itk.nrrd"):
        vol = load_volume(tmp_path / name)
        np.testing.assert_allclose(vol.direction, expected, atol=1e-12)
        np.testing.assert_allclose(vol.spacing, [0.5, 0.7, 0.9])
        np.testing.assert_allclose(vol.index_to_lps([[1, 0, 0]])[0], [1, 2, 3.5])
        assert vol.hu.shape == (6, 5, 4)
        assert vol.hu[1, 2, 3] == 1 * 20 + 2 * 4 + 3
    assert load_volume(tmp_path / "itk.mha").meta["anatomical_orientation"] == "ILP"


# -- format variants -------------------------------------------------------------------------------
def _slices(vol: Volume) -> list[bytes]:
    return [vol.hu[k].astype("<i2").tobytes() for k in range(vol.hu.shape[0])]


def _nrrd_pattern(vol: Volume, d: Path) -> Path:
    for k, chunk in enumerate(_slices(vol)):
        (d / f"slice.{k:03d}").write_bytes(chunk)
    nk = vol.hu.shape[0]
    (d / "h.nhdr").write_text(_nrrd_header(vol, f"data file: slice.%03d 0 {nk - 1} 1 2"))
    return d / "h.nhdr"


def _nrrd_pattern_descending(vol: Volume, d: Path) -> Path:
    nk = vol.hu.shape[0]
    for k, chunk in enumerate(_slices(vol)):
        (d / f"s{nk - k}.raw").write_bytes(chunk)  # slice k lives in file number nk - k
    (d / "h.nhdr").write_text(_nrrd_header(vol, f"data file: s%d.raw {nk} 1 -1"))
    return d / "h.nhdr"


def _nrrd_list(vol: Volume, d: Path) -> Path:
    names = []
    for k, chunk in enumerate(_slices(vol)):
        names.append(f"part {k}.bin")  # names with spaces are legal in a LIST
        (d / names[-1]).write_bytes(chunk)
    (d / "h.nhdr").write_text(_nrrd_header(vol, "data file: LIST 2", *names))
    return d / "h.nhdr"


def _nrrd_byte_skip_end(vol: Volume, d: Path) -> Path:
    (d / "h.raw").write_bytes(b"some scanner preamble" * 5 + _le_bytes(vol))
    (d / "h.nhdr").write_text(_nrrd_header(vol, "byte skip: -1", "data file: h.raw"))
    return d / "h.nhdr"


def _nrrd_line_and_byte_skip(vol: Volume, d: Path) -> Path:
    (d / "h.raw").write_bytes(b"line one\nline two\n1234567" + _le_bytes(vol))
    (d / "h.nhdr").write_text(_nrrd_header(vol, "line skip: 2", "byte skip: 7", "data file: ./h.raw"))
    return d / "h.nhdr"


def _nrrd_big_endian(vol: Volume, d: Path) -> Path:
    text = _nrrd_header(vol).replace("endian: little", "endian: big")
    (d / "h.nrrd").write_bytes(text.encode() + b"\n" + vol.hu.astype(">i2").tobytes())
    return d / "h.nrrd"


def _nrrd_ras(vol: Volume, d: Path) -> Path:
    dirs, origin = _nrrd_geometry(vol, np.diag([-1.0, -1.0, 1.0]))
    text = _nrrd_header(vol).replace("left-posterior-superior", "RAS")
    lps_dirs, lps_origin = _nrrd_geometry(vol)
    text = text.replace(lps_dirs, dirs).replace(lps_origin, origin)
    (d / "h.nrrd").write_bytes(text.encode() + b"\n" + _le_bytes(vol))
    return d / "h.nrrd"


def _nrrd_las(vol: Volume, d: Path) -> Path:
    dirs, origin = _nrrd_geometry(vol, np.diag([1.0, -1.0, 1.0]))
    text = _nrrd_header(vol).replace("left-posterior-superior", "left-anterior-superior")
    lps_dirs, lps_origin = _nrrd_geometry(vol)
    text = text.replace(lps_dirs, dirs).replace(lps_origin, origin)
    (d / "h.nrrd").write_bytes(text.encode() + b"\n" + _le_bytes(vol))
    return d / "h.nrrd"


def _nrrd_ascii(vol: Volume, d: Path) -> Path:
    values = vol.hu.reshape(-1, 10 if vol.hu.size % 10 == 0 else 1)
    body = "\n".join(" ".join(str(int(x)) for x in row) for row in values)
    (d / "h.nrrd").write_text(_nrrd_header(vol, encoding="ascii") + "\n" + body + "\n")
    return d / "h.nrrd"


def _nrrd_hex(vol: Volume, d: Path) -> Path:
    digits = _le_bytes(vol).hex()
    body = "\n".join(digits[i : i + 64] for i in range(0, len(digits), 64))
    (d / "h.nrrd").write_text(_nrrd_header(vol, encoding="hex") + "\n" + body + "\n")
    return d / "h.nrrd"


def _nrrd_gzip_byte_skip(vol: Volume, d: Path) -> Path:
    # With compression, byte skip counts decompressed bytes.
    payload = gzip.compress(b"\x00" * 16 + _le_bytes(vol))
    (d / "h.nrrd").write_bytes((_nrrd_header(vol, "byte skip: 16", encoding="gz") + "\n").encode() + payload)
    return d / "h.nrrd"


def _nrrd_gzip_members(vol: Volume, d: Path) -> Path:
    raw = _le_bytes(vol)
    half = len(raw) // 2 + 1
    (d / "h.raw.gz").write_bytes(
        gzip.compress(raw[:half]) + gzip.compress(raw[half:])
    )  # like `cat a.gz b.gz`
    (d / "h.nhdr").write_text(_nrrd_header(vol, "data file: h.raw.gz", encoding="gzip"))
    return d / "h.nhdr"


def _nrrd_bzip2(vol: Volume, d: Path) -> Path:
    payload = bz2.compress(_le_bytes(vol))
    (d / "h.nrrd").write_bytes((_nrrd_header(vol, encoding="bzip2") + "\n").encode() + payload)
    return d / "h.nrrd"


def _nrrd_aliases(vol: Volume, d: Path) -> Path:
    (d / "h.raw").write_bytes(_le_bytes(vol))
    text = _nrrd_header(vol, "# a comment", "DataFile: h.raw", "patient:=Eve", type_="signed short int")
    (d / "h.nhdr").write_text(text.replace("NRRD0004", "NRRD0005").replace("sizes:", "Sizes:"))
    return d / "h.nhdr"


def _nrrd_singleton_axis(vol: Volume, d: Path) -> Path:
    dirs, origin = _nrrd_geometry(vol)
    ni, nj, nk = vol.shape_ijk
    text = (
        f"NRRD0004\ntype: int16_t\ndimension: 4\nspace: LPS\nsizes: 1 {ni} {nj} {nk}\n"
        f"space directions: none {dirs}\nkinds: list domain domain domain\nendian: little\nencoding: raw\n"
        f"space origin: {origin}\n\n"
    )
    (d / "h.nrrd").write_bytes(text.encode() + _le_bytes(vol))
    return d / "h.nrrd"


NRRD_VARIANTS = [
    pytest.param(_nrrd_pattern, id="pattern-subdim"),
    pytest.param(_nrrd_pattern_descending, id="pattern-descending"),
    pytest.param(_nrrd_list, id="list"),
    pytest.param(_nrrd_byte_skip_end, id="byte-skip--1"),
    pytest.param(_nrrd_line_and_byte_skip, id="line-and-byte-skip"),
    pytest.param(_nrrd_big_endian, id="big-endian"),
    pytest.param(_nrrd_ras, id="space-RAS"),
    pytest.param(_nrrd_las, id="space-LAS"),
    pytest.param(_nrrd_ascii, id="ascii"),
    pytest.param(_nrrd_hex, id="hex"),
    pytest.param(_nrrd_gzip_byte_skip, id="gzip-byte-skip"),
    pytest.param(_nrrd_gzip_members, id="gzip-multi-member"),
    pytest.param(_nrrd_bzip2, id="bzip2"),
    pytest.param(_nrrd_aliases, id="aliases"),
    pytest.param(_nrrd_singleton_axis, id="singleton-channel-axis"),
]


@pytest.mark.parametrize("make", NRRD_VARIANTS)
def test_nrrd_variants(phantom: Volume, tmp_path: Path, make: Callable) -> None:
    vol = formats.read_nrrd(make(phantom, tmp_path))
    _assert_same_volume(vol, phantom, "nrrd")
    assert vol.meta["format"] == "nrrd"
    assert vol.meta["warnings"] == []


def _mha_list(vol: Volume, d: Path, subdim: str = "") -> Path:
    names = []
    for k, chunk in enumerate(_slices(vol)):
        names.append(f"sl{k}.raw")
        (d / names[-1]).write_bytes(chunk)
    (d / "h.mhd").write_text(_mha_header(vol, data_file=f"LIST {subdim}".strip()) + "\n".join(names) + "\n")
    return d / "h.mhd"


def _mha_pattern(vol: Volume, d: Path) -> Path:
    for k, chunk in enumerate(_slices(vol)):
        (d / f"sl{k + 1:03d}.raw").write_bytes(chunk)
    (d / "h.mhd").write_text(_mha_header(vol, data_file=f"sl%03d.raw 1 {vol.hu.shape[0]} 1"))
    return d / "h.mhd"


def _mha_msb(vol: Volume, d: Path, key: str) -> Path:
    (d / "h.mha").write_bytes(_mha_header(vol, f"{key} = True").encode() + vol.hu.astype(">i2").tobytes())
    return d / "h.mha"


def _mha_synonyms(vol: Volume, d: Path) -> Path:
    keys = {"offset": "Position", "spacing": "ElementSize", "matrix": "Orientation"}
    text = _mha_header(vol, keys=keys).replace("NDims", "ndims")  # keys are matched case-insensitively
    (d / "h.mha").write_bytes(text.encode() + _le_bytes(vol))
    return d / "h.mha"


def _mha_header_size(vol: Volume, d: Path, size: int) -> Path:
    (d / "h.raw").write_bytes(b"\xff" * 64 + _le_bytes(vol))
    (d / "h.mhd").write_text(_mha_header(vol, f"HeaderSize = {size}", data_file="h.raw"))
    return d / "h.mhd"


def _mha_zlib_no_size(vol: Volume, d: Path) -> Path:
    text = _mha_header(vol, "CompressedData = True")
    (d / "h.mha").write_bytes(text.encode() + zlib.compress(_le_bytes(vol)))
    return d / "h.mha"


def _mha_ascii(vol: Volume, d: Path) -> Path:
    body = "\n".join(" ".join(str(int(x)) for x in row) for row in vol.hu.reshape(-1, vol.hu.shape[2]))
    (d / "h.mha").write_text(_mha_header(vol, "BinaryData = False") + body + "\n")
    return d / "h.mha"


MHA_VARIANTS = [
    pytest.param(_mha_list, id="list"),
    pytest.param(lambda v, d: _mha_list(v, d, "2D"), id="list-2D"),
    pytest.param(_mha_pattern, id="pattern"),
    pytest.param(lambda v, d: _mha_msb(v, d, "BinaryDataByteOrderMSB"), id="BinaryDataByteOrderMSB"),
    pytest.param(lambda v, d: _mha_msb(v, d, "ElementByteOrderMSB"), id="ElementByteOrderMSB"),
    pytest.param(_mha_synonyms, id="Position-ElementSize-Orientation"),
    pytest.param(lambda v, d: _mha_header_size(v, d, 64), id="HeaderSize"),
    pytest.param(lambda v, d: _mha_header_size(v, d, -1), id="HeaderSize--1"),
    pytest.param(_mha_zlib_no_size, id="zlib-without-size"),
    pytest.param(_mha_ascii, id="ascii"),
]


@pytest.mark.parametrize("make", MHA_VARIANTS)
def test_metaimage_variants(phantom: Volume, tmp_path: Path, make: Callable) -> None:
    vol = formats.read_metaimage(make(phantom, tmp_path))
    _assert_same_volume(vol, phantom, "metaimage")
    assert vol.meta["format"] == "metaimage"
    assert vol.meta["warnings"] == []


@pytest.mark.parametrize(
    "met_type",
    ["MET_CHAR", "MET_UCHAR", "MET_SHORT", "MET_USHORT", "MET_INT", "MET_UINT", "MET_FLOAT", "MET_DOUBLE"],
)
def test_metaimage_element_types(tmp_path: Path, met_type: str) -> None:
    dtype = np.dtype(formats._MET_TYPES[met_type])
    values = (np.arange(3 * 4 * 5) % 100 - (50 if dtype.kind in "if" else 0)).astype(dtype).reshape(5, 4, 3)
    head = f"NDims = 3\nDimSize = 3 4 5\nElementType = {met_type}\nElementDataFile = LOCAL\n"
    (tmp_path / "t.mha").write_bytes(head.encode() + values.astype(dtype.newbyteorder("<")).tobytes())
    vol = formats.read_metaimage(tmp_path / "t.mha")
    assert vol.hu.dtype == dtype
    assert np.array_equal(vol.hu, values)
    assert vol.is_hu == (dtype.kind != "u")
    assert any(
        "uncalibrated" in w or "not calibrated" in w or "unsigned" in w for w in vol.meta["warnings"]
    ) == (dtype.kind == "u")


def test_nrrd_without_space_directions_assumes_lps_and_warns(tmp_path: Path) -> None:
    values = np.arange(2 * 3 * 4, dtype="<f4").reshape(4, 3, 2) - 1000
    text = "NRRD0001\ntype: float\ndimension: 3\nsizes: 2 3 4\nspacings: 0.5 NaN -2\naxis mins: 1 2 3\n"
    (tmp_path / "t.nrrd").write_bytes(
        (text + "endian: little\nencoding: raw\n\n").encode() + values.tobytes()
    )
    vol = formats.read_nrrd(tmp_path / "t.nrrd")
    np.testing.assert_array_equal(vol.hu, values)
    np.testing.assert_allclose(vol.spacing, [0.5, 1.0, 2.0])
    np.testing.assert_allclose(vol.direction, np.diag([1.0, 1.0, -1.0]))  # negative spacing runs backwards
    np.testing.assert_allclose(vol.origin, [1, 2, 3])
    joined = " ".join(vol.meta["warnings"])
    assert "orientation unknown" in joined and "LPS" in joined and "nan" in joined
    assert vol.is_hu


def test_unsigned_and_non_negative_samples_are_flagged_uncalibrated(phantom: Volume, tmp_path: Path) -> None:
    raw = phantom.with_values((phantom.hu.astype(np.int32) + 1024).astype(np.uint16))
    for path in (
        formats.write_metaimage(raw, tmp_path / "u.mha"),
        formats.write_nrrd(raw, tmp_path / "u.nrrd"),
        formats.write_nifti(raw, tmp_path / "u.nii"),
    ):
        vol = load_volume(path)
        assert vol.hu.dtype == np.uint16
        assert not vol.is_hu
        assert any("raw scanner units" in w for w in vol.meta["warnings"])
    shifted = phantom.with_values(phantom.hu + 1024)  # signed, but nothing below 0: no air at -1000
    vol = load_volume(formats.write_nrrd(shifted, tmp_path / "s.nrrd"))
    assert not vol.is_hu
    assert any("smallest sample is 24" in w for w in vol.meta["warnings"])


# -- NIfTI -----------------------------------------------------------------------------------------
def test_nifti_ras_affine_becomes_lps(tmp_path: Path) -> None:
    rot = rotation((0.3, -1.0, 2.0), 33.0)
    ras_axes = rot * np.array([0.8, 1.1, 2.5])  # columns: RAS direction times voxel size
    affine = np.eye(4)
    affine[:3, :3] = ras_axes
    affine[:3, 3] = [12.5, -40.0, 75.0]
    data = np.full((5, 6, 7), -1000, np.int16)  # nibabel order (i, j, k)
    data[1, 2, 3] = 1500
    img = nib.Nifti1Image(data, affine)
    img.set_sform(affine, code=1)
    img.set_qform(np.eye(4), code=0)
    nib.save(img, tmp_path / "ras.nii.gz")

    vol = load_volume(tmp_path / "ras.nii.gz")
    flip = np.diag([-1.0, -1.0, 1.0])
    # float32 affine in the file: 1e-5 mm at these magnitudes (<= 100 mm), 1e-6 on unit vectors
    np.testing.assert_allclose(vol.origin, [-12.5, 40.0, 75.0], atol=1e-5)
    np.testing.assert_allclose(vol.direction, flip @ rot, atol=1e-6)
    np.testing.assert_allclose(vol.spacing, [0.8, 1.1, 2.5], atol=1e-6)
    assert vol.hu.shape == (7, 6, 5) and vol.hu.flags.c_contiguous
    assert vol.hu[3, 2, 1] == 1500 and (vol.hu == 1500).sum() == 1
    ras_point = affine @ [1, 2, 3, 1]
    np.testing.assert_allclose(vol.index_to_lps([[1, 2, 3]])[0], flip @ ras_point[:3], atol=1e-5)
    assert vol.meta["affine_source"] == "sform"


def _set_scaling(path: Path, slope: float, inter: float) -> None:
    """Patch scl_slope/scl_inter (bytes 112-119 of a little-endian NIfTI-1 header): nibabel.save resets it."""
    data = bytearray(path.read_bytes())
    data[112:120] = np.array([slope, inter], "<f4").tobytes()
    path.write_bytes(bytes(data))


def test_nifti_qform_pixdim_and_scaling(tmp_path: Path) -> None:
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    affine = np.diag([-0.7, 0.9, 1.3, 1.0])
    affine[:3, 3] = [5, 6, 7]
    img = nib.Nifti1Image(data, affine)
    img.set_sform(np.eye(4), code=0)
    img.set_qform(affine, code=1)
    nib.save(img, tmp_path / "q.nii")
    _set_scaling(tmp_path / "q.nii", 1.0, -1024.0)
    vol = formats.read_nifti(tmp_path / "q.nii")
    assert vol.meta["affine_source"] == "qform"
    assert vol.hu.dtype == np.int16  # whole-number scaling stays integer
    np.testing.assert_array_equal(vol.hu, data.transpose(2, 1, 0).astype(np.int32) - 1024)
    np.testing.assert_allclose(vol.direction, np.diag([1.0, -1.0, 1.0]), atol=1e-6)  # R-going i -> L-going
    np.testing.assert_allclose(vol.origin, [-5, -6, 7], atol=1e-5)

    nib.save(img, tmp_path / "s.nii")
    _set_scaling(tmp_path / "s.nii", 0.5, -1000.0)
    scaled = formats.read_nifti(tmp_path / "s.nii")
    assert scaled.hu.dtype == np.float32
    np.testing.assert_allclose(scaled.hu, data.transpose(2, 1, 0) * 0.5 - 1000)

    img.set_qform(affine, code=0)
    img.header["pixdim"][1:4] = [0.7, 0.9, 1.3]
    nib.save(img, tmp_path / "p.nii")
    bare = formats.read_nifti(tmp_path / "p.nii")
    assert bare.meta["affine_source"] == "pixdim"
    np.testing.assert_allclose(bare.spacing, [0.7, 0.9, 1.3], atol=1e-6)
    np.testing.assert_allclose(bare.direction, np.eye(3))
    assert any("orientation unknown" in w for w in bare.meta["warnings"])


def test_nifti_singleton_fourth_dimension_is_accepted(tmp_path: Path) -> None:
    data = np.arange(3 * 4 * 5, dtype=np.int16).reshape(3, 4, 5, 1) - 100
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "t.nii")
    vol = formats.read_nifti(tmp_path / "t.nii")
    np.testing.assert_array_equal(vol.hu, data[..., 0].transpose(2, 1, 0))


# -- real data -------------------------------------------------------------------------------------
@pytest.mark.real_data
@pytest.mark.skipif(not HEADSQ.is_dir(), reason=f"real data folder {HEADSQ} is absent")
def test_headsq_nhdr_matches_approx_hu_mha() -> None:
    raw = load_volume(HEADSQ / "original" / "quarter.nhdr")  # data file: quarter.%d 1 93 1
    assert raw.shape_ijk == (64, 64, 93)
    np.testing.assert_allclose(raw.spacing, [3.2, 3.2, 1.5])
    assert raw.meta["format"] == "nrrd"
    assert not raw.is_hu  # raw values are about HU + 1024 (README)
    assert any("orientation unknown" in w for w in raw.meta["warnings"])
    assert raw.hu[0].tobytes() == (HEADSQ / "original" / "quarter.1").read_bytes()  # first file = slice 0

    approx = load_volume(HEADSQ / "headsq_quarter_approxHU.mha")
    assert approx.is_hu and approx.hu.shape == raw.hu.shape
    # README: the .mha holds (raw & 0x7fff) - 1024 with z flipped (index 0 inferior).
    expected = ((raw.hu & 0x7FFF).astype(np.int32) - 1024)[::-1]
    assert approx.hu[0, 10, 20] == expected[0, 10, 20]
    assert np.array_equal(approx.hu, expected)


@pytest.mark.real_data
@pytest.mark.skipif(not VHF_MHA.is_file(), reason=f"real data file {VHF_MHA} is absent")
def test_vhf_head_metaimage() -> None:
    vol = load_volume(VHF_MHA)
    assert vol.hu.shape == (234, 272, 256)  # hu[k, j, i] = (z, y, x)
    np.testing.assert_array_equal(vol.origin, [128.0, 120.0, 1500.0])
    np.testing.assert_array_equal(vol.spacing, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(vol.direction, np.eye(3))
    assert (int(vol.hu.min()), int(vol.hu.max())) == (-1024, 3063)
    assert vol.is_hu and vol.meta["warnings"] == []


# -- writers ---------------------------------------------------------------------------------------
def test_writer_arguments_are_checked(phantom: Volume, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"`path` must end in \.mha or \.mhd, got 'x\.nrrd'"):
        formats.write_metaimage(phantom, tmp_path / "x.nrrd")
    with pytest.raises(ValueError, match=r"`encoding` must be 'gzip' or 'raw', got 'bzip2'"):
        formats.write_nrrd(phantom, tmp_path / "x.nrrd", encoding="bzip2")
    with pytest.raises(TypeError, match="`volume` must be a Volume"):
        formats.write_nifti(phantom.hu, tmp_path / "x.nii")  # type: ignore[arg-type]
    with pytest.raises(OutputError, match="folder.nrrd: cannot write: No such file or directory"):
        formats.write_nrrd(phantom, tmp_path / "no" / "such" / "folder.nrrd")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("name", "write"),
    [
        ("old.mha", lambda v, p: formats.write_metaimage(v, p, compress=False)),
        ("old.nrrd", lambda v, p: formats.write_nrrd(v, p, encoding="raw")),
        ("old.nhdr", lambda v, p: formats.write_nrrd(v, p, encoding="gzip")),
    ],
)
def test_failed_write_leaves_old_file_and_no_temporary(
    phantom: Volume, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, write: Callable
) -> None:
    target = tmp_path / name
    target.write_bytes(b"previous contents")

    def failing_chunks(data: np.ndarray):
        yield memoryview(b"half of the samples")
        raise RuntimeError("disk unplugged")

    monkeypatch.setattr(formats, "_byte_chunks", failing_chunks)
    with pytest.raises(RuntimeError, match="disk unplugged"):
        write(phantom, target)
    assert target.read_bytes() == b"previous contents"
    assert [p.name for p in tmp_path.iterdir()] == [name]


def test_failed_nifti_write_leaves_no_file(
    phantom: Volume, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full_disk(img: object, filename: str) -> None:
        Path(filename).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(nib, "save", full_disk)
    with pytest.raises(OutputError, match="h.nii.gz: cannot write: No space left on device"):
        formats.write_nifti(phantom, tmp_path / "h.nii.gz")
    assert list(tmp_path.iterdir()) == []


def test_written_files_have_normal_permissions(phantom: Volume, tmp_path: Path) -> None:
    path = formats.write_nrrd(phantom, tmp_path / "h.nrrd")
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


# -- invalid inputs --------------------------------------------------------------------------------
def _truncate(path: Path, n: int) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[:-n])
    return path


def _corrupt_middle(path: Path, start: int) -> Path:
    data = bytearray(path.read_bytes())
    mid = start + (len(data) - start) // 2
    data[mid : mid + 64] = bytes(b ^ 0x5A for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))
    return path


def _header_end(path: Path, marker: bytes) -> int:
    return path.read_bytes().index(marker) + len(marker)


def _bad_truncated_mha(v: Volume, d: Path) -> Path:
    return _truncate(formats.write_metaimage(v, d / "t.mha", compress=False), 100)


def _bad_truncated_mha_zlib(v: Volume, d: Path) -> Path:
    return _truncate(formats.write_metaimage(v, d / "t.mha"), 500)


def _bad_truncated_zlib_stream(v: Volume, d: Path) -> Path:
    text = _mha_header(v, "CompressedData = True")  # no CompressedDataSize: the stream itself ends short
    (d / "t.mha").write_bytes(text.encode() + zlib.compress(_le_bytes(v))[:-300])
    return d / "t.mha"


def _bad_missing_raw(v: Volume, d: Path) -> Path:
    path = formats.write_metaimage(v, d / "t.mhd", compress=False)
    (d / "t.raw").unlink()
    return path


def _bad_missing_nhdr_raw(v: Volume, d: Path) -> Path:
    path = formats.write_nrrd(v, d / "t.nhdr", encoding="raw")
    (d / "t.raw").unlink()
    return path


def _bad_missing_slice(v: Volume, d: Path) -> Path:
    path = _nrrd_pattern(v, d)
    (d / "slice.005").unlink()
    return path


def _bad_truncated_slice(v: Volume, d: Path) -> Path:
    path = _nrrd_pattern(v, d)
    _truncate(d / "slice.007", 10)
    return path


def _bad_text(d: Path, name: str, content: bytes) -> Path:
    (d / name).write_bytes(content)
    return d / name


def _bad_nrrd_list_count(v: Volume, d: Path) -> Path:
    return _bad_text(d, "t.nhdr", _nrrd_header(v, "data file: LIST", "a.raw", "b.raw").encode())


def _bad_corrupt_gzip_nrrd(v: Volume, d: Path) -> Path:
    path = formats.write_nrrd(v, d / "t.nrrd")
    return _corrupt_middle(path, _header_end(path, b"\n\n"))


def _bad_corrupt_gzip_nii(v: Volume, d: Path) -> Path:
    return _corrupt_middle(formats.write_nifti(v, d / "t.nii.gz"), 0)


def _bad_corrupt_zlib_mha(v: Volume, d: Path) -> Path:
    path = formats.write_metaimage(v, d / "t.mha")
    return _corrupt_middle(path, _header_end(path, b"ElementDataFile = LOCAL\n"))


def _bad_nifti(d: Path, data: np.ndarray, affine: np.ndarray | None = None, name: str = "t.nii") -> Path:
    nib.save(nib.Nifti1Image(data, np.eye(4) if affine is None else affine), d / name)
    return d / name


def _sheared() -> np.ndarray:
    a = np.eye(4)
    a[0, 1] = 0.3
    return a


def _bad_nrrd_shear(v: Volume, d: Path) -> Path:
    text = _nrrd_header(v)
    dirs, _ = _nrrd_geometry(v)
    text = text.replace(dirs, "(1,0,0) (0.2,1,0) (0,0,1)")
    return _bad_text(d, "t.nrrd", text.encode() + b"\n" + _le_bytes(v))


BAD = [
    pytest.param(
        _bad_truncated_mha, r"attached data is truncated: expected \d+ bytes, found \d+", id="truncated-mha"
    ),
    pytest.param(
        _bad_truncated_mha_zlib,
        r"truncated: the header says \d+ compressed bytes, found \d+",
        id="truncated-mha-zlib",
    ),
    pytest.param(
        _bad_truncated_zlib_stream,
        r"truncated: expected \d+ bytes after zlib decompression, found \d+",
        id="truncated-zlib-stream",
    ),
    pytest.param(_bad_missing_raw, r"detached data file 't\.raw' is missing", id="missing-mhd-raw"),
    pytest.param(_bad_missing_nhdr_raw, r"detached data file 't\.raw' is missing", id="missing-nhdr-raw"),
    pytest.param(_bad_missing_slice, r"detached data file 'slice\.005' is missing", id="missing-slice-file"),
    pytest.param(
        _bad_truncated_slice,
        r"data file 'slice\.007' is truncated: expected \d+ bytes, found \d+",
        id="truncated-slice-file",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", b"NRRX0004\ntype: short\n"),
        "not a NRRD file",
        id="bad-nrrd-magic",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", b"\x89PNG\r\n\x1a\n\0\0"), "not a NRRD file", id="png-as-nrrd"
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", b"NRRD0009\n"), "unsupported NRRD version", id="nrrd-version"
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", _nrrd_header(v, type_="block").encode()),
        "unsupported NRRD type 'block'",
        id="nrrd-type-block",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", _nrrd_header(v, type_="complex").encode()),
        "unsupported NRRD type 'complex'",
        id="nrrd-type-unknown",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", _nrrd_header(v, encoding="zrl").encode()),
        "unsupported NRRD encoding 'zrl'",
        id="nrrd-encoding",
    ),
    pytest.param(
        lambda v, d: _bad_text(
            d, "t.nrrd", b"NRRD0004\ntype: short\ndimension: 2\nsizes: 4 4\nencoding: raw\n\n" + bytes(32)
        ),
        "2 spatial axes",
        id="nrrd-2d",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4\n"),
        "must give 3 positive sizes",
        id="nrrd-sizes-count",
    ),
    pytest.param(
        lambda v, d: _bad_text(
            d,
            "t.nrrd",
            b"NRRD0004\ntype: short\ndimension: 4\nsizes: 3 2 2 2\n"
            b"kinds: RGB-color domain domain domain\nencoding: raw\n\n",
        ),
        "axis 0 is not spatial and has 3 samples",
        id="nrrd-vector",
    ),
    pytest.param(
        lambda v, d: _bad_text(
            d,
            "t.nrrd",
            _nrrd_header(v).replace("left-posterior-superior", "right-anterior-superior-time").encode(),
        ),
        "has a time axis",
        id="nrrd-time-space",
    ),
    pytest.param(_bad_nrrd_list_count, "lists 2 data files, but sizes", id="nrrd-list-count"),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", _nrrd_header(v).encode()),
        "no blank line before attached data",
        id="nrrd-no-data",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nrrd", b"NRRD0004\nsizes: 2 2 2\n\n"),
        "no 'dimension' field",
        id="nrrd-missing-field",
    ),
    pytest.param(_bad_nrrd_shear, "not perpendicular", id="nrrd-shear"),
    pytest.param(_bad_corrupt_gzip_nrrd, "gzip data is corrupted", id="corrupt-gzip-nrrd"),
    pytest.param(_bad_corrupt_zlib_mha, "zlib data is corrupted", id="corrupt-zlib-mha"),
    pytest.param(_bad_corrupt_gzip_nii, "corrupted or truncated", id="corrupt-gzip-nii"),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", _mha_header(v).replace("NDims = 3", "NDims = 2").encode()),
        "NDims = 2; only 3-D",
        id="mha-2d",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", _mha_header(v, "ElementNumberOfChannels = 3").encode()),
        "3 channels per voxel",
        id="mha-channels",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", _mha_header(v).replace("MET_SHORT", "MET_STRING").encode()),
        "unsupported MetaImage ElementType 'MET_STRING'",
        id="mha-type",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", b"\x00\x01\x02garbage\n"),
        "not a MetaImage header",
        id="mha-binary",
    ),
    pytest.param(lambda v, d: _bad_text(d, "t.mha", b""), "empty", id="mha-empty"),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", b"NDims = 3\nDimSize = 2 2 2\n"),
        "no ElementDataFile",
        id="mha-no-datafile",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.mha", b"NDims = 3\nDimSize = 2 2 x\nElementDataFile = LOCAL\n"),
        "DimSize must be whole numbers",
        id="mha-bad-number",
    ),
    pytest.param(
        lambda v, d: _bad_text(
            d,
            "t.mha",
            _mha_header(v)
            .replace(" ".join(repr(float(x)) for x in v.direction.T.ravel()), "1 0 0 0.3 1 0 0 0 1")
            .encode(),
        ),
        "not perpendicular",
        id="mha-shear",
    ),
    pytest.param(
        lambda v, d: _bad_nifti(d, np.zeros((4, 4, 4, 3), np.int16)), r"4-D .*\(3 volumes\)", id="nifti-4d"
    ),
    pytest.param(lambda v, d: _bad_nifti(d, np.zeros((4, 4), np.int16)), "2-D", id="nifti-2d"),
    pytest.param(
        lambda v, d: _bad_nifti(d, np.zeros((4, 4, 4), np.int16), _sheared()),
        "not perpendicular",
        id="nifti-shear",
    ),
    pytest.param(
        lambda v, d: _bad_text(d, "t.nii", b"not a nifti file at all" * 20),
        "not a single-file NIfTI",
        id="nifti-garbage",
    ),
    pytest.param(
        lambda v, d: _truncate(formats.write_nifti(v, d / "t.nii"), 1000),
        "corrupted or truncated",
        id="nifti-truncated",
    ),
]


@pytest.mark.parametrize(("make", "match"), BAD)
def test_bad_input_raises_one_line_volume_error(
    phantom: Volume, tmp_path: Path, make: Callable, match: str
) -> None:
    path = make(phantom, tmp_path)
    with pytest.raises(VolumeError, match=match) as info:
        load_volume(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")  # names the file ...
    assert "\n" not in message  # ... in one line
    assert info.value.__cause__ is None  # no raw struct/zlib/KeyError chained underneath


# --- headers that disagree with their data (silently wrong volumes before) ------------------------------------
def test_metaimage_with_more_data_than_its_dimsize_is_refused_not_read_sheared(tmp_path: Path) -> None:
    vol = Volume(np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6), (1.0, 1.0, 1.0), (0, 0, 0), np.eye(3))
    short = Volume(vol.hu[:, :, :5], vol.spacing, vol.origin, vol.direction)  # DimSize says 5 columns, data has 6
    (tmp_path / "h.mha").write_bytes(_mha_header(short).encode() + _le_bytes(vol))
    with pytest.raises(VolumeError, match=r"h\.mha: .* holds 40 bytes more than the header's sizes give \(200\)"):
        formats.read_metaimage(tmp_path / "h.mha")


@pytest.mark.parametrize("spacing", ["0 1 1", "1e-30 1e-30 1", "1 1 1e30"])
def test_metaimage_voxel_sizes_no_ct_has_are_one_line(tmp_path: Path, spacing: str) -> None:
    vol = Volume(np.zeros((3, 4, 5), np.int16), (1.0, 1.0, 1.0), (0, 0, 0), np.eye(3))
    header = _mha_header(vol).replace("ElementSpacing = 1.0 1.0 1.0", f"ElementSpacing = {spacing}")
    (tmp_path / "h.mha").write_bytes(header.encode() + _le_bytes(vol))
    with pytest.raises(VolumeError, match=r"h\.mha: (`spacing` must be 3 positive|voxel size .* is outside)"):
        load_volume(tmp_path / "h.mha")


@pytest.mark.parametrize("pixdim", [[0.0, 1.0, 1.0], [np.nan, 1.0, 1.0]])
def test_nifti_without_affine_and_bad_pixdim_is_refused_not_one_mm(tmp_path: Path, pixdim) -> None:
    img = nib.Nifti1Image(np.zeros((3, 4, 5), np.int16), np.eye(4))
    img.set_sform(np.eye(4), code=0)
    img.set_qform(np.eye(4), code=0)
    nib.save(img, tmp_path / "p.nii")  # nibabel writes pixdim from the affine: the damage is done to the bytes
    raw = bytearray((tmp_path / "p.nii").read_bytes())
    raw[80:92] = np.asarray(pixdim, "<f4").tobytes()  # pixdim[1:4], float32 at byte 80
    (tmp_path / "p.nii").write_bytes(bytes(raw))
    with pytest.raises(VolumeError, match=r"p\.nii: pixdim\[1:4\] .* must be positive voxel sizes"):
        formats.read_nifti(tmp_path / "p.nii")


def test_nifti_with_an_empty_dimension_is_one_line(tmp_path: Path) -> None:
    nib.save(nib.Nifti1Image(np.zeros((3, 4, 5), np.int16), np.eye(4)), tmp_path / "z.nii")
    raw = bytearray((tmp_path / "z.nii").read_bytes())
    raw[44:46] = (0).to_bytes(2, "little")  # dim[2] = 0 (dim is the int16[8] at byte 40)
    (tmp_path / "z.nii").write_bytes(bytes(raw))
    with pytest.raises(VolumeError, match=r"z\.nii: .*dim"):
        formats.read_nifti(tmp_path / "z.nii")
