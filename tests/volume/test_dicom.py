"""DICOM series reader and writer: round trips, series choice, geometry problems, compression, real data."""

from __future__ import annotations

import math
import shutil
import zlib
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.dataset import Dataset
from pydicom.pixels import get_decoder, get_encoder
from pydicom.sequence import Sequence
from pydicom.uid import (
    JPEG2000,
    ExplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGLSLossless,
    RLELossless,
    generate_uid,
)

from facerecon.volume import MissingExtraError, Volume, VolumeError
from facerecon.volume import dicom as dicom_mod
from facerecon.volume.dicom import read_dicom_series, write_dicom_series
from tests.phantoms import head_phantom, rotation

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
VHF = SHARED_DATA / "vhf-head"

# Geometry tolerance after a write/read cycle: DS strings hold at most 16 characters, i.e. 11-14 significant
# digits for these magnitudes (|x| < 1000 mm), so positions and cosines come back to ~1e-11 mm; spacing is
# then re-derived from position differences and the direction re-orthonormalised. 1e-4 mm (the orthonormality
# tolerance of Volume) bounds all of this with a wide margin and is far below any anatomical scale.
GEOM_ATOL = 1e-4


# ------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ct_phantom() -> Volume:
    """Oblique (17 degrees about a skew axis), anisotropic 45 x 66 x 52 head phantom, int16 HU."""
    return head_phantom(scale=0.4, spacing=(2.0, 1.7, 2.5)).volume


def ramp_volume(
    shape_kji: tuple[int, int, int] = (8, 10, 12),
    *,
    spacing: tuple[float, float, float] = (0.9, 1.1, 2.0),
    origin: tuple[float, float, float] = (-20.0, 15.0, 100.0),
    direction: np.ndarray | None = None,
    values: str = "k",
) -> Volume:
    """A tiny volume whose samples are linear in the index (so linear interpolation is exact)."""
    kk, jj, ii = np.meshgrid(*[np.arange(n) for n in shape_kji], indexing="ij")
    hu = {"k": 100 * kk + 3 * jj + ii - 500, "j": 10 * jj + kk - 200}[values].astype(np.int16)
    return Volume(hu, spacing, origin, np.eye(3) if direction is None else direction)


def edit(path: Path, change) -> None:
    ds = pydicom.dcmread(path)
    change(ds)
    ds.save_as(path, enforce_file_format=True)


def stored_pixels(ds: Dataset) -> np.ndarray:
    return np.frombuffer(ds.PixelData, dtype="<i2").reshape(ds.Rows, ds.Columns)


def assert_same_grid(a: Volume, b: Volume) -> None:
    np.testing.assert_allclose(a.spacing, b.spacing, atol=GEOM_ATOL)
    np.testing.assert_allclose(a.origin, b.origin, atol=GEOM_ATOL)
    np.testing.assert_allclose(a.direction, b.direction, atol=GEOM_ATOL)


def set_z(path: Path, z: float) -> None:
    def change(ds: Dataset) -> None:
        x, y, _ = (float(v) for v in ds.ImagePositionPatient)
        ds.ImagePositionPatient = [x, y, z]

    edit(path, change)


# ------------------------------------------------------------------------------------------------------------
# round trips
# ------------------------------------------------------------------------------------------------------------
def test_round_trip_oblique_shuffled(ct_phantom: Volume, tmp_path: Path) -> None:
    files = write_dicom_series(ct_phantom, tmp_path / "w", patient_name="Round^Trip")
    assert len(files) == ct_phantom.hu.shape[0]
    # Shuffle on disk: random file names, instance numbers running against the positions.
    rng = np.random.default_rng(1)
    shuffled = tmp_path / "shuffled"
    shuffled.mkdir()
    for n, (src, name) in enumerate(zip(files, rng.permutation(len(files)), strict=True)):
        ds = pydicom.dcmread(src)
        ds.InstanceNumber = len(files) - n
        ds.save_as(shuffled / f"x{name:03d}", enforce_file_format=True)
    vol = read_dicom_series(shuffled)
    assert vol.hu.dtype == np.int16
    np.testing.assert_array_equal(vol.hu, ct_phantom.hu)
    assert_same_grid(vol, ct_phantom)
    assert vol.is_hu
    assert vol.meta["format"] == "dicom" and vol.meta["modality"] == "CT"
    assert vol.meta["n_files"] == len(files) and vol.meta["warnings"] == []
    assert vol.meta["series_uid"] == str(pydicom.dcmread(files[0]).SeriesInstanceUID)
    assert vol.meta["transfer_syntax"] == ExplicitVRLittleEndian.name
    assert vol.meta["rescale"] == {"present": True, "slope": 1.0, "intercept": 0.0, "per_slice": False}


def test_round_trip_positions_decreasing_along_normal(ct_phantom: Volume, tmp_path: Path) -> None:
    # A left-handed grid: k runs against cross(i, j), so the written positions decrease along the normal.
    flipped = Volume(
        ct_phantom.hu, ct_phantom.spacing, ct_phantom.origin, ct_phantom.direction @ np.diag([1, 1, -1])
    )
    write_dicom_series(flipped, tmp_path)
    vol = read_dicom_series(tmp_path)
    n_k = flipped.hu.shape[0]
    # The reader returns k along the normal: the same samples at the same LPS points, k reversed.
    np.testing.assert_array_equal(vol.hu, flipped.hu[::-1])
    np.testing.assert_allclose(vol.direction[:, 2], -flipped.direction[:, 2], atol=GEOM_ATOL)
    np.testing.assert_allclose(np.linalg.det(vol.direction), 1.0, atol=1e-9)
    ijk = np.array([[0, 0, 0], [51, 65, 44], [7, 30, 12]], float)
    np.testing.assert_allclose(
        vol.index_to_lps(ijk * [1, 1, -1] + [0, 0, n_k - 1]), flipped.index_to_lps(ijk), atol=GEOM_ATOL
    )


def test_round_trip_float_volume_is_quantised_within_half_a_step(tmp_path: Path) -> None:
    base = ramp_volume()
    hu = base.hu.astype(np.float32) * 0.37 + 0.123  # fractional values: written with a slope
    vol_in = base.with_values(hu)
    write_dicom_series(vol_in, tmp_path)
    vol = read_dicom_series(tmp_path)
    slope = vol.meta["rescale"]["slope"]
    assert vol.hu.dtype == np.float32 and slope != 1.0
    # Quantisation error is at most half a step (slope), plus float32 rounding of values ~300.
    np.testing.assert_allclose(vol.hu, hu, atol=slope / 2 + 1e-4)


# ------------------------------------------------------------------------------------------------------------
# slice positions: irregular, gaps, duplicates, tilt
# ------------------------------------------------------------------------------------------------------------
def test_irregular_steps_are_resampled_with_a_warning(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    z = 100.0 + 2.0 * np.arange(8)
    z[3] += 0.6  # steps 2.6 then 1.4 around slice 3
    z[6] -= 0.3
    for f, zk in zip(files, z, strict=True):
        set_z(f, float(zk))
    vol = read_dicom_series(tmp_path)
    assert vol.hu.dtype == np.float32 and vol.hu.shape == vol_in.hu.shape
    assert any("irregular slice steps" in w and "resampled" in w for w in vol.meta["warnings"])
    assert vol.meta["resampled"]["n_source_slices"] == 8
    np.testing.assert_allclose(vol.spacing[2], 2.0, atol=GEOM_ATOL)
    # Samples are linear in k (100 per slice), so linear interpolation along z is exact.
    targets = 100.0 + 2.0 * np.arange(8)
    expected_k_part = np.interp(targets, z, 100.0 * np.arange(8))
    expected = vol_in.hu.astype(float) - 100.0 * np.arange(8)[:, None, None] + expected_k_part[:, None, None]
    np.testing.assert_allclose(vol.hu, expected, atol=1e-3)


def test_gap_larger_than_twice_the_step_is_refused(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)
    files[4].unlink()
    files[5].unlink()  # positions 106 -> 112 mm: a 6 mm step, 3x the median
    with pytest.raises(
        VolumeError, match=r"gap in the series: IM00004\.dcm \(at 106\.000 mm\) and IM00007\.dcm"
    ):
        read_dicom_series(tmp_path)


def test_one_missing_slice_is_interpolated_with_a_warning(tmp_path: Path) -> None:
    # Exactly 2x the median step is not "more than 2x": the missing slice is interpolated, and said so.
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    files[4].unlink()
    vol = read_dicom_series(tmp_path)
    assert vol.hu.shape == vol_in.hu.shape
    assert any("IM00004.dcm and IM00006.dcm" in w for w in vol.meta["warnings"])
    np.testing.assert_allclose(vol.hu, vol_in.hu, atol=1e-3)  # linear in k: the average is the missing slice


def test_copy_of_the_same_instance_is_used_once(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    shutil.copy(files[2], tmp_path / "copy_of_3.dcm")
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert any(
        "duplicate file(s) of the same SOP instance" in w and "copy_of_3.dcm" in w
        for w in vol.meta["warnings"]
    )


def test_same_position_identical_pixels_used_once(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    ds = pydicom.dcmread(files[2])
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.save_as(tmp_path / "resent.dcm", enforce_file_format=True)
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert vol.hu.dtype == np.int16
    assert any("same position" in w and "resent.dcm" in w for w in vol.meta["warnings"])


def test_same_position_different_pixels_is_ambiguous(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)
    ds = pydicom.dcmread(files[2])
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.PixelData = (stored_pixels(ds) + 5).astype("<i2").tobytes()
    ds.save_as(tmp_path / "other.dcm", enforce_file_format=True)
    with pytest.raises(VolumeError, match=r"ambiguous duplicate slices: IM00003\.dcm and other\.dcm"):
        read_dicom_series(tmp_path)


def test_gantry_tilt_is_corrected(tmp_path: Path) -> None:
    # Samples linear in j, so the in-plane linear interpolation of the correction is exact off the edges.
    vol_in = ramp_volume((8, 20, 6), spacing=(1.0, 0.8, 2.0), values="j")
    files = write_dicom_series(vol_in, tmp_path)
    tilt = 10.0
    per_slice = 2.0 * math.tan(math.radians(tilt))  # mm along +y (the j axis) per 2 mm slice step
    for k, f in enumerate(files):

        def change(ds: Dataset, k: int = k) -> None:
            x, y, z = (float(v) for v in ds.ImagePositionPatient)
            ds.ImagePositionPatient = [x, y + k * per_slice, z]

        edit(f, change)
    vol = read_dicom_series(tmp_path)
    assert any("gantry tilt" in w and f"{tilt:.2f} degrees" in w for w in vol.meta["warnings"])
    np.testing.assert_allclose(vol.meta["tilt_correction"]["tilt_deg"], tilt, atol=1e-6)
    # Output grid: orthogonal, k along the normal, centred between the extreme slice offsets.
    centre = 7 * per_slice / 2
    np.testing.assert_allclose(vol.direction, np.eye(3), atol=GEOM_ATOL)
    np.testing.assert_allclose(vol.spacing, [1.0, 0.8, 2.0], atol=GEOM_ATOL)
    np.testing.assert_allclose(vol.origin, vol_in.origin + [0, centre, 0], atol=GEOM_ATOL)
    # Output pixel j of slice k sits at source row j - (k * per_slice - centre) / 0.8 of file k.
    k = np.arange(8)[:, None]
    j_src = np.arange(20)[None, :] - (k * per_slice - centre) / 0.8
    expected = 10 * j_src + k - 200
    inside = (j_src >= 0) & (j_src <= 19)
    got = vol.hu[:, :, 3]
    np.testing.assert_allclose(got[inside], expected[inside], atol=1e-3)
    assert np.all(got[~inside] == vol.hu.min())  # shifted in from outside the field: air (the minimum)
    assert vol.meta["pixel_padding"]["n_voxels_filled"] == 6 * int((~inside).sum())


def test_tilt_below_the_limit_is_ignored(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    for k, f in enumerate(files):  # 0.05 degrees: below the 0.1 degree limit

        def change(ds: Dataset, k: int = k) -> None:
            x, y, z = (float(v) for v in ds.ImagePositionPatient)
            ds.ImagePositionPatient = [x, y + k * 2.0 * math.tan(math.radians(0.05)), z]

        edit(f, change)
    vol = read_dicom_series(tmp_path)
    assert vol.meta["tilt_correction"] is None and vol.hu.dtype == np.int16
    np.testing.assert_array_equal(vol.hu, vol_in.hu)


# ------------------------------------------------------------------------------------------------------------
# series selection and mixed content
# ------------------------------------------------------------------------------------------------------------
def test_mixed_rows_names_the_odd_file(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)

    def crop(ds: Dataset) -> None:
        ds.PixelData = stored_pixels(ds)[:-2].copy().tobytes()
        ds.Rows = ds.Rows - 2

    edit(files[5], crop)
    with pytest.raises(VolumeError, match=r"IM00006\.dcm: mixed series: IM00006\.dcm has 8x12 pixels"):
        read_dicom_series(tmp_path)


def test_mixed_orientation_names_the_odd_file(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)
    edit(files[2], lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0, 0, -1]))
    with pytest.raises(VolumeError, match=r"IM00003\.dcm: mixed series: .*ImageOrientationPatient"):
        read_dicom_series(tmp_path)


def test_localizer_in_the_series_is_skipped(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path / "s")
    ds = pydicom.dcmread(files[0])
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.ImageType = ["ORIGINAL", "PRIMARY", "LOCALIZER"]
    ds.ImageOrientationPatient = [1, 0, 0, 0, 0, -1]
    ds.save_as(tmp_path / "s" / "scout.dcm", enforce_file_format=True)
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert any("localizer" in w for w in vol.meta["warnings"])


def test_largest_series_chosen_others_listed_and_selectable(tmp_path: Path) -> None:
    big, small = ramp_volume(), ramp_volume((5, 10, 12), origin=(0.0, 0.0, 0.0))
    write_dicom_series(big, tmp_path / "a", series_uid="1.2.826.0.1.3680043.8.498.1")
    write_dicom_series(small, tmp_path / "b", series_uid="1.2.826.0.1.3680043.8.498.2")
    vol = read_dicom_series(tmp_path)
    assert vol.meta["series_uid"] == "1.2.826.0.1.3680043.8.498.1"
    np.testing.assert_array_equal(vol.hu, big.hu)
    assert vol.meta["other_series"] == [
        {
            "series_uid": "1.2.826.0.1.3680043.8.498.2",
            "modality": "CT",
            "description": "facerecon export",
            "n_slices": 5,
        }
    ]
    assert vol.meta["warnings"] == []
    other = read_dicom_series(tmp_path, series_uid="1.2.826.0.1.3680043.8.498.2")
    np.testing.assert_array_equal(other.hu, small.hu)
    assert_same_grid(other, small)
    with pytest.raises(
        VolumeError, match=r"no image series with SeriesInstanceUID 9\.9; available: .*498\.1 \(CT, 8"
    ):
        read_dicom_series(tmp_path, series_uid="9.9")


def test_tied_series_pick_the_first_and_warn(tmp_path: Path) -> None:
    write_dicom_series(ramp_volume(), tmp_path / "a", series_uid="1.2.3.2")
    write_dicom_series(ramp_volume(), tmp_path / "b", series_uid="1.2.3.1")
    vol = read_dicom_series(tmp_path)
    assert vol.meta["series_uid"] == "1.2.3.2"  # first by file name (folder a), not by UID
    assert any("2 CT series have 8 slices each" in w for w in vol.meta["warnings"])


def test_only_mr_is_refused(tmp_path: Path) -> None:
    write_dicom_series(ramp_volume(), tmp_path, modality="MR")
    with pytest.raises(VolumeError, match=r"modality MR, not CT.*`series_uid` cannot override"):
        read_dicom_series(tmp_path)


def test_choosing_an_mr_series_is_refused(tmp_path: Path) -> None:
    write_dicom_series(ramp_volume(), tmp_path / "ct")
    write_dicom_series(ramp_volume(), tmp_path / "mr", modality="MR", series_uid="1.2.3.4")
    vol = read_dicom_series(tmp_path)  # CT wins over an equally large MR without a tie warning
    assert vol.meta["modality"] == "CT" and vol.meta["warnings"] == []
    assert vol.meta["other_series"][0]["modality"] == "MR"
    with pytest.raises(VolumeError, match=r"series 1\.2\.3\.4 has modality MR, not CT"):
        read_dicom_series(tmp_path, series_uid="1.2.3.4")


def test_non_dicom_files_are_skipped_with_a_warning(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    write_dicom_series(vol_in, tmp_path / "s")
    (tmp_path / "notes.txt").write_text("scanned 2024\n")
    (tmp_path / "s" / ".DS_Store").write_bytes(b"\0\0\0\1Bud1" * 20)
    (tmp_path / "s" / "fake.dcm").write_bytes(b"not really DICOM" * 20)
    (tmp_path / "DICOMDIR").write_bytes(b"\0" * 128 + b"DICM")  # DICOMDIR files are skipped, not counted
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert any(w.startswith("skipped 3 non-DICOM file(s) of 12 checked") for w in vol.meta["warnings"])


def test_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(VolumeError, match=r"the folder is empty"):
        read_dicom_series(tmp_path)


def test_folder_of_text_files(tmp_path: Path) -> None:
    for n in range(3):
        (tmp_path / f"readme{n}.txt").write_text("hello\n" * 40)
    with pytest.raises(VolumeError, match=r"no DICOM files found \(3 files checked\)") as err:
        read_dicom_series(tmp_path)
    assert err.value.path == tmp_path


def test_not_a_folder(tmp_path: Path) -> None:
    with pytest.raises(VolumeError, match="no such folder"):
        read_dicom_series(tmp_path / "missing")
    (tmp_path / "f.dcm").write_bytes(b"x")
    with pytest.raises(VolumeError, match="not a folder"):
        read_dicom_series(tmp_path / "f.dcm")


def test_truncated_file_is_named(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume((8, 40, 40)), tmp_path)
    data = files[3].read_bytes()
    files[3].write_bytes(data[: len(data) // 2])
    with pytest.raises(VolumeError, match=r"IM00004\.dcm: truncated or corrupt DICOM file") as err:
        read_dicom_series(tmp_path)
    assert err.value.path == files[3]


def test_file_truncated_in_its_header_is_named(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)
    files[5].write_bytes(files[5].read_bytes()[:600])
    with pytest.raises(VolumeError, match=r"IM00006\.dcm: truncated or corrupt DICOM file"):
        read_dicom_series(tmp_path)


def test_garbage_after_the_dicom_prefix_is_named(tmp_path: Path) -> None:
    write_dicom_series(ramp_volume(), tmp_path / "s")
    (tmp_path / "s" / "bad.dcm").write_bytes(b"\0" * 128 + b"DICM" + np.random.default_rng(0).bytes(2000))
    with pytest.raises(VolumeError, match=r"bad\.dcm: truncated or corrupt DICOM file: no File Meta"):
        read_dicom_series(tmp_path)


def test_non_image_dicom_files_are_ignored_with_a_note(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    write_dicom_series(vol_in, tmp_path / "s")
    shutil.copy(get_testdata_file("test-SR.dcm"), tmp_path / "report.dcm")
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert "ignored DICOM files without image data (1 SR)" in vol.meta["warnings"]


def test_missing_position_is_a_clear_error(tmp_path: Path) -> None:
    files = write_dicom_series(ramp_volume(), tmp_path)
    edit(files[1], lambda ds: delattr(ds, "ImagePositionPatient"))
    with pytest.raises(VolumeError, match=r"IM00002\.dcm: ImagePositionPatient is missing: cannot place"):
        read_dicom_series(tmp_path)


# ------------------------------------------------------------------------------------------------------------
# values: rescale per slice, padding, progress
# ------------------------------------------------------------------------------------------------------------
def test_rescale_per_slice(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)

    def shift_intercept(ds: Dataset) -> None:
        ds.RescaleIntercept = -1024
        ds.PixelData = (stored_pixels(ds) + 1024).astype("<i2").tobytes()

    edit(files[2], shift_intercept)
    vol = read_dicom_series(tmp_path)
    assert vol.hu.dtype == np.int16  # slope 1 and integral intercepts everywhere
    np.testing.assert_array_equal(vol.hu, vol_in.hu)
    assert vol.meta["rescale"]["per_slice"] and vol.meta["rescale"]["intercept"] == {
        "min": -1024.0,
        "max": 0.0,
    }

    def half_slope(ds: Dataset) -> None:
        ds.RescaleSlope = 0.5
        ds.PixelData = (stored_pixels(ds) * 2).astype("<i2").tobytes()

    edit(files[5], half_slope)
    vol = read_dicom_series(tmp_path)
    assert vol.hu.dtype == np.float32
    np.testing.assert_array_equal(vol.hu, vol_in.hu)


def test_values_beyond_int16_fall_back_to_float32(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    edit(files[6], lambda ds: setattr(ds, "RescaleIntercept", 32700))  # 32800.. > 32767
    vol = read_dicom_series(tmp_path)
    assert vol.hu.dtype == np.float32
    np.testing.assert_array_equal(vol.hu[6], vol_in.hu[6].astype(np.float32) + 32700)
    np.testing.assert_array_equal(vol.hu[:6], vol_in.hu[:6])
    assert any("int16 range" in w for w in vol.meta["warnings"])


def test_pixel_padding_becomes_air(tmp_path: Path) -> None:
    vol_in = ramp_volume()
    files = write_dicom_series(vol_in, tmp_path)
    for f in files:

        def pad(ds: Dataset) -> None:
            px = stored_pixels(ds).copy()
            px[:2, :3] = -2000
            ds.PixelData = px.astype("<i2").tobytes()
            ds.add_new(0x00280120, "SS", -2000)  # PixelPaddingValue; VR SS as PixelRepresentation is 1

        edit(f, pad)
    vol = read_dicom_series(tmp_path)
    valid = np.ones(vol_in.hu.shape, bool)
    valid[:, :2, :3] = False
    air = vol_in.hu[valid].min()  # the minimum of the valid (unpadded) samples: -497
    assert np.all(vol.hu[~valid] == air)
    np.testing.assert_array_equal(vol.hu[valid], vol_in.hu[valid])
    assert vol.meta["pixel_padding"]["n_voxels_filled"] == 8 * 6
    assert any("PixelPaddingValue -2000" in w for w in vol.meta["warnings"])


def test_progress_is_reported(tmp_path: Path) -> None:
    write_dicom_series(ramp_volume(), tmp_path)
    calls: list[tuple[float, str]] = []
    read_dicom_series(tmp_path, progress=lambda f, m: calls.append((f, m)))
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and 0 < fractions[0]
    assert calls[-1][1] == "reading slice 8/8"


# ------------------------------------------------------------------------------------------------------------
# multi-frame
# ------------------------------------------------------------------------------------------------------------
def _enhanced_ct(vol: Volume, path: Path, *, per_frame_groups: bool = True) -> None:
    """Write `vol` as one enhanced CT file, frames in shuffled order, geometry in functional groups."""
    n_k, n_j, n_i = vol.hu.shape
    order = np.random.default_rng(3).permutation(n_k)
    meta = pydicom.dataset.FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.dataset.FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.SeriesInstanceUID, ds.StudyInstanceUID = generate_uid(), generate_uid()
    ds.Rows, ds.Columns, ds.NumberOfFrames = n_j, n_i, n_k
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    shared = Dataset()
    measures = Dataset()
    measures.PixelSpacing = [float(vol.spacing[1]), float(vol.spacing[0])]
    measures.SliceThickness = float(vol.spacing[2])
    orientation = Dataset()
    orientation.ImageOrientationPatient = [float(v) for v in (*vol.direction[:, 0], *vol.direction[:, 1])]
    transform = Dataset()
    transform.RescaleSlope, transform.RescaleIntercept, transform.RescaleType = 1, -1024, "HU"
    shared.PixelMeasuresSequence = Sequence([measures])
    shared.PlaneOrientationSequence = Sequence([orientation])
    shared.PixelValueTransformationSequence = Sequence([transform])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    if per_frame_groups:
        items = []
        for k in order:
            item, position = Dataset(), Dataset()
            position.ImagePositionPatient = [float(v) for v in vol.index_to_lps(np.array([[0, 0, k]]))[0]]
            item.PlanePositionSequence = Sequence([position])
            items.append(item)
        ds.PerFrameFunctionalGroupsSequence = Sequence(items)
    ds.PixelData = (vol.hu[order].astype(np.int32) + 1024).astype("<i2").tobytes()
    ds.save_as(path, enforce_file_format=True)


def test_enhanced_multiframe_ct(ct_phantom: Volume, tmp_path: Path) -> None:
    _enhanced_ct(ct_phantom, tmp_path / "enhanced.dcm")
    vol = read_dicom_series(tmp_path)
    np.testing.assert_array_equal(vol.hu, ct_phantom.hu)
    assert vol.hu.dtype == np.int16
    assert_same_grid(vol, ct_phantom)
    assert vol.meta["n_files"] == 1 and vol.meta["n_slices"] == ct_phantom.hu.shape[0]


def test_multiframe_without_per_frame_positions_is_refused(tmp_path: Path) -> None:
    _enhanced_ct(ramp_volume(), tmp_path / "legacy.dcm", per_frame_groups=False)
    with pytest.raises(
        VolumeError, match=r"legacy\.dcm: multi-frame image \(8 frames\) without per-frame positions"
    ):
        read_dicom_series(tmp_path)


# ------------------------------------------------------------------------------------------------------------
# compressed transfer syntaxes
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("syntax", [RLELossless, JPEGLSLossless, JPEG2000Lossless], ids=lambda s: s.keyword)
def test_compressed_ct_series_round_trip(ct_phantom: Volume, tmp_path: Path, syntax) -> None:
    encoder = get_encoder(syntax)
    if not encoder.is_available:
        pytest.skip(f"no {syntax.name} encoder installed ({', '.join(encoder.missing_dependencies)})")
    for f in write_dicom_series(ct_phantom, tmp_path):
        ds = pydicom.dcmread(f)
        ds.compress(syntax, generate_instance_uid=False)
        ds.save_as(f, enforce_file_format=True)
    vol = read_dicom_series(tmp_path)
    assert vol.meta["transfer_syntax"] == syntax.name
    np.testing.assert_array_equal(vol.hu, ct_phantom.hu)  # lossless
    assert_same_grid(vol, ct_phantom)


def _series_from_test_file(name: str, folder: Path, n: int = 3) -> Dataset:
    """Copy one of pydicom's test images `n` times as a CT series stacked 1.5 mm apart (pixels untouched)."""
    src = pydicom.dcmread(get_testdata_file(name))
    folder.mkdir()
    series = generate_uid()
    for k in range(n):
        ds = pydicom.dcmread(get_testdata_file(name))
        ds.Modality = "CT"
        ds.SeriesInstanceUID = series
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
        normal = np.cross(*np.reshape([float(v) for v in ds.ImageOrientationPatient], (2, 3)))
        ds.ImagePositionPatient = [
            float(v) for v in np.array(ds.ImagePositionPatient, float) + 1.5 * k * normal
        ]
        ds.save_as(folder / f"{k}.dcm", enforce_file_format=True)
    return src


def test_pydicom_jpeg2000_ct_decodes_through_the_reader(tmp_path: Path) -> None:
    src = _series_from_test_file("693_J2KI.dcm", tmp_path / "j2k")
    assert src.file_meta.TransferSyntaxUID == JPEG2000
    vol = read_dicom_series(tmp_path / "j2k")
    raw = src.pixel_array
    expected = raw * float(src.RescaleSlope) + float(src.RescaleIntercept)
    # This file declares PixelPaddingValue -2000: padded pixels become the minimum valid value.
    padded = raw == int(src.PixelPaddingValue)
    assert padded.any()
    expected[padded] = expected[~padded].min()
    assert vol.meta["pixel_padding"]["n_voxels_filled"] == 3 * int(padded.sum())
    assert vol.hu.shape == (3, 512, 512)
    for k in range(3):
        np.testing.assert_array_equal(vol.hu[k], expected)
    np.testing.assert_allclose(vol.spacing, [*np.array(src.PixelSpacing, float)[::-1], 1.5], atol=GEOM_ATOL)


@pytest.mark.parametrize(
    "name", ["MR_small_RLE.dcm", "MR_small_jpeg_ls_lossless.dcm", "MR_small_jp2klossless.dcm"]
)
def test_pydicom_compressed_test_files_decode_losslessly(tmp_path: Path, name: str) -> None:
    # pydicom ships these compressed copies of MR_small.dcm only as MR; relabelled as CT they exercise the
    # decoders through the reader and must give MR_small.dcm's samples exactly.
    _series_from_test_file(name, tmp_path / "s", n=2)
    reference = pydicom.dcmread(get_testdata_file("MR_small.dcm")).pixel_array
    vol = read_dicom_series(tmp_path / "s")
    np.testing.assert_array_equal(vol.hu[0], reference)
    np.testing.assert_array_equal(vol.hu[1], reference)


def test_missing_decoder_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _series_from_test_file("693_J2KI.dcm", tmp_path / "j2k")
    # Simulate an install without pylibjpeg/gdcm/pillow: the decoder has no usable plugin.
    monkeypatch.setattr(get_decoder(JPEG2000), "_available", {})
    with pytest.raises(
        MissingExtraError,
        match=r"0\.dcm: transfer syntax JPEG 2000 Image Compression needs an "
        r"image decoder: pip install 'facerecon\[compressed\]'",
    ):
        read_dicom_series(tmp_path / "j2k")


def test_missing_decoder_reported_by_pydicom_at_decode_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _series_from_test_file("693_J2KI.dcm", tmp_path / "j2k")
    # If our availability check passes but pydicom then finds no plugin, its RuntimeError is translated too.
    monkeypatch.setattr(get_decoder(JPEG2000), "_available", {})
    monkeypatch.setattr(dicom_mod, "get_decoder", lambda ts: type("Ready", (), {"is_available": True})())
    with pytest.raises(MissingExtraError, match=r"pip install 'facerecon\[compressed\]'"):
        read_dicom_series(tmp_path / "j2k")


# ------------------------------------------------------------------------------------------------------------
# writer
# ------------------------------------------------------------------------------------------------------------
def test_writer_geometry_tags(tmp_path: Path) -> None:
    direction = rotation((0.0, 0.0, 1.0), 30.0)
    vol_in = ramp_volume(spacing=(0.7, 0.9, 3.0), direction=direction)
    files = write_dicom_series(vol_in, tmp_path, patient_name="Doe^Jane")
    ds = pydicom.dcmread(files[1])
    assert ds.file_meta.TransferSyntaxUID == ExplicitVRLittleEndian
    assert [float(v) for v in ds.PixelSpacing] == [0.9, 0.7]  # row spacing (j) first
    np.testing.assert_allclose(
        [float(v) for v in ds.ImageOrientationPatient], [*direction[:, 0], *direction[:, 1]]
    )
    np.testing.assert_allclose(
        [float(v) for v in ds.ImagePositionPatient], vol_in.origin + 3.0 * direction[:, 2]
    )
    assert float(ds.SliceThickness) == 3.0 and str(ds.PatientName) == "Doe^Jane" and ds.Modality == "CT"
    assert all(len(str(v)) <= 16 for v in [*ds.ImagePositionPatient, *ds.ImageOrientationPatient])
    assert not list(tmp_path.glob(".*.tmp"))


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(VolumeError, match="must be new or empty"):
        write_dicom_series(ramp_volume(), tmp_path)
    with pytest.raises(ValueError, match="`modality` must be 'CT' or 'MR'"):
        write_dicom_series(ramp_volume(), tmp_path / "a", modality="PT")
    nan = ramp_volume().hu.astype(np.float32)
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        write_dicom_series(ramp_volume().with_values(nan), tmp_path / "b")


# ------------------------------------------------------------------------------------------------------------
# the real series
# ------------------------------------------------------------------------------------------------------------
def _read_mha(path: Path) -> tuple[dict[str, str], np.ndarray]:
    """Tiny MetaImage reader for the one file used here (zlib-compressed int16 little-endian, LOCAL data)."""
    raw = path.read_bytes()
    header: dict[str, str] = {}
    pos = 0
    while True:
        end = raw.index(b"\n", pos)
        key, _, value = raw[pos:end].decode("ascii").partition("=")
        header[key.strip()] = value.strip()
        pos = end + 1
        if key.strip() == "ElementDataFile":
            break
    assert header["ElementDataFile"] == "LOCAL" and header["ElementType"] == "MET_SHORT"
    dims = [int(v) for v in header["DimSize"].split()]
    data = zlib.decompress(raw[pos:]) if header.get("CompressedData") == "True" else raw[pos:]
    return header, np.frombuffer(data, dtype="<i2").reshape(dims[::-1])


@pytest.mark.real_data
def test_real_vhf_series_matches_the_cropped_metaimage() -> None:
    if not (VHF / "dicom").is_dir():
        pytest.skip(f"real data not found at {VHF.resolve()} (../shared/data next to the project)")
    vol = read_dicom_series(VHF / "dicom")
    assert vol.hu.shape == (234, 512, 512) and vol.hu.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, [1, 1, 1])
    np.testing.assert_allclose(vol.origin, [0, 0, 1500])
    np.testing.assert_allclose(vol.direction, np.eye(3))
    assert vol.meta["patient_position"] == "HFS" and vol.is_hu and vol.meta["warnings"] == []
    assert vol.meta["rescale"]["intercept"] == -1024.0

    header, mha = _read_mha(VHF / "vhf_head_1mm.mha")
    assert mha.shape == (234, 272, 256)
    offset = np.array([float(v) for v in header["Offset"].split()])
    mha_spacing = np.array([float(v) for v in header["ElementSpacing"].split()])
    # mha voxel (i, j, k) -> LPS (identity TransformMatrix) -> DICOM continuous index.
    corners = np.array([[0, 0, 0], [mha.shape[2] - 1, mha.shape[1] - 1, mha.shape[0] - 1]], float)
    lps = offset + corners * mha_spacing
    ijk = (vol.lps_to_ijk @ np.c_[lps, np.ones(2)].T).T[:, :3]
    np.testing.assert_allclose(ijk, np.rint(ijk), atol=1e-9)  # the grids coincide voxel for voxel
    (i0, j0, k0), (i1, j1, k1) = np.rint(ijk).astype(int)
    assert (i0, j0, k0, i1, j1, k1) == (128, 120, 0, 383, 391, 233)
    np.testing.assert_array_equal(vol.hu[k0 : k1 + 1, j0 : j1 + 1, i0 : i1 + 1], mha)


# --- headers that disagree with their data (issue: silently wrong volumes, tracebacks) ------------------------
def _edited_series(tmp_path: Path, change, *, every: bool = True) -> Path:
    files = write_dicom_series(ramp_volume(), tmp_path / "s")
    for f in files if every else files[:1]:
        edit(f, change)
    return tmp_path / "s"


@pytest.mark.parametrize("slope", ["0", "0.0"])
def test_a_zero_rescale_slope_is_refused_not_read_as_one(tmp_path: Path, slope: str) -> None:
    folder = _edited_series(tmp_path, lambda ds: setattr(ds, "RescaleSlope", slope), every=False)
    with pytest.raises(VolumeError, match=r"invalid RescaleSlope 0\.0"):
        read_dicom_series(folder)


@pytest.mark.parametrize("spacing", [[0, 0], [-1.0, 1.0], [1e-30, 1e-30], [1e30, 1.0]])
def test_pixel_spacing_outside_any_ct_is_one_line(tmp_path: Path, spacing) -> None:
    folder = _edited_series(tmp_path, lambda ds: setattr(ds, "PixelSpacing", spacing))
    with pytest.raises(VolumeError, match=r"PixelSpacing .* mm is outside 0\.001-100 mm"):
        read_dicom_series(folder)


def test_columns_that_disagree_with_the_pixel_data_are_refused_not_read_sheared(tmp_path: Path) -> None:
    folder = _edited_series(tmp_path, lambda ds: setattr(ds, "Columns", ds.Columns - 2))
    with pytest.raises(VolumeError, match=r"Rows 10 x Columns 10 .* need 200 bytes of pixel data, the file has 240"):
        read_dicom_series(folder)


def test_a_series_too_large_for_memory_is_refused_before_allocating(tmp_path: Path) -> None:
    def huge(ds):
        ds.Rows = ds.Columns = 65535

    folder = _edited_series(tmp_path, huge)
    with pytest.raises(VolumeError, match=r"the series would need \d+\.\d GiB \(8 x 65535 x 65535 samples\)"):
        read_dicom_series(folder)


@pytest.fixture
def hang_guard():
    """A read that blocks fails the test run after 30 s instead of hanging CI."""
    import faulthandler

    faulthandler.dump_traceback_later(30, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def test_a_named_pipe_in_a_series_folder_is_skipped_and_counted_not_opened(tmp_path: Path, hang_guard) -> None:
    import os

    write_dicom_series(ramp_volume(), tmp_path / "s")
    os.mkfifo(tmp_path / "s" / "a_pipe")
    vol = read_dicom_series(tmp_path / "s")
    assert vol.shape_ijk == (12, 10, 8)
    assert any("1 entries that are not regular files" in w and "a_pipe" in w for w in vol.meta["warnings"])


def test_an_unreadable_subfolder_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A subfolder the user may not read (as root every folder is readable, so the walk's error is simulated)."""
    import os

    from facerecon.volume import dicom

    write_dicom_series(ramp_volume(), tmp_path / "s")
    real_walk = os.walk

    def walk(top, onerror=None, **kw):
        onerror(PermissionError(13, "Permission denied", str(Path(top) / "locked")))
        yield from real_walk(top, onerror=onerror, **kw)

    monkeypatch.setattr(dicom.os, "walk", walk)
    vol = read_dicom_series(tmp_path / "s")
    assert any("1 entries that cannot be read: locked (Permission denied)" in w for w in vol.meta["warnings"])


def test_a_pipe_as_the_input_or_as_a_data_file_is_one_line(tmp_path: Path, hang_guard) -> None:
    import os

    from facerecon.volume.io import load_volume

    os.mkfifo(tmp_path / "p.mha")
    with pytest.raises(VolumeError, match=r"p\.mha: not a regular file"):
        load_volume(tmp_path / "p.mha")
    os.mkfifo(tmp_path / "data.raw")
    (tmp_path / "h.mhd").write_text("ObjectType = Image\nNDims = 3\nDimSize = 2 2 2\nElementType = MET_SHORT\n"
                                    "ElementSpacing = 1 1 1\nElementDataFile = data.raw\n")  # fmt: skip
    with pytest.raises(VolumeError, match=r"h\.mhd: data file data\.raw is not a regular file"):
        load_volume(tmp_path / "h.mhd")


def test_a_damaged_file_the_series_does_not_need_is_skipped_and_reported(tmp_path: Path) -> None:
    """Like pydicom's UN_sequence.dcm beside one's CT: a file whose header cannot be parsed, when no slice of the
    chosen series is missing, is skipped with a note (3D Slicer's import does so) instead of sinking the load."""
    files = write_dicom_series(ramp_volume(), tmp_path / "s")
    other = write_dicom_series(ramp_volume((4, 6, 6)), tmp_path / "other")  # another series, another study
    (tmp_path / "s" / "other_damaged.dcm").write_bytes(other[0].read_bytes()[:600])  # cut in its header
    vol = read_dicom_series(tmp_path / "s")
    assert vol.shape_ijk == (12, 10, 8)
    assert any("skipped unreadable file other_damaged.dcm" in w and "has no gap it could fill" in w
               for w in vol.meta["warnings"])  # fmt: skip
    # The same damage to a slice of the series (its slice is then missing): the series is refused.
    (tmp_path / "s" / "other_damaged.dcm").unlink()
    files[3].write_bytes(files[3].read_bytes()[:600])
    with pytest.raises(VolumeError, match=r"IM00004\.dcm: truncated or corrupt DICOM file: .*misses a slice"):
        read_dicom_series(tmp_path / "s")
