"""DICOM ultrasound cine loops (US Multi-frame), as a scanner exports them: read for sensorless work.

Files are written with pydicom (tests/io/dicomfactory.py) in the layouts scanners send: the B-mode
image inside a larger screen, its pixel size only in the Sequence of Ultrasound Regions (cm), the
frame time in ms; uncompressed, RLE and JPEG baseline (YBR_FULL_422) pixel data.
"""
from __future__ import annotations

import json

import numpy as np
import pydicom
import pytest

from dc2core.cli import main
from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep
from dc2core.simulate.case import simulate_sweep
from dicomfactory import region, write_us_cine

SCREEN = (120, 180)  # rows, columns of the exported screen
AT = (12, 30)  # where the B-mode image sits on it (row, column)


@pytest.fixture(scope="module")
def sweep():
    return simulate_sweep(11, n_frames=12, height=96, width=128)


def _screen(frames):
    """The sweep's frames on a scanner's screen: grey side panel, a text-like pattern, black."""
    t, h, w = frames.shape
    out = np.zeros((t,) + SCREEN, np.uint8)
    out[:, :, -20:] = 90  # side panel
    out[:, 2:8, 40:100] = 255  # "text" above the image
    out[:, AT[0]:AT[0] + h, AT[1]:AT[1] + w] = frames
    return out


def _region_of(sweep, **kw):
    t, h, w = sweep.frames.shape
    return region(AT[1], AT[0], AT[1] + w - 1, AT[0] + h - 1, sweep.spacing[0], sweep.spacing[1], **kw)


@pytest.mark.parametrize("encoding, rgb", [("raw", False), ("rle", False), ("raw", True), ("jpeg", False),
                                           ("jpeg", True)])
def test_a_cine_loop_reads_cropped_to_its_region_with_its_pixel_size_and_time(tmp_path, sweep, encoding, rgb):
    path = write_us_cine(tmp_path / "cine.dcm", _screen(sweep.frames), regions=[_region_of(sweep)],
                         frame_time_ms=40.0, encoding=encoding, rgb=rgb)
    s = read_sweep(path)
    assert s.frames.shape == sweep.frames.shape and s.poses is None
    assert s.spacing == pytest.approx(sweep.spacing) and s.meta["spacing_source"] == "ultrasound region"
    np.testing.assert_allclose(s.timestamps, 0.04 * np.arange(sweep.n_frames))
    err = np.abs(s.frames.astype(int) - sweep.frames.astype(int))
    if encoding == "jpeg":  # lossy: close, not equal
        assert err.mean() < 3.0
    else:
        assert err.max() <= (1 if rgb else 0)  # RGB grey -> grey rounds the BT.601 weights
    assert s.name == "cine" and s.meta["format"] == "dicom" and "cropped to the ultrasound region" in s.meta["note"]


def test_simpleitk_decodes_what_pydicom_decodes(tmp_path, sweep):
    """The pixels (decoded by SimpleITK/GDCM) are the file's as pydicom itself decodes them: frame
    order, rows and columns as stored."""
    screen = _screen(sweep.frames)
    path = write_us_cine(tmp_path / "c.dcm", screen, regions=[region(0, 0, SCREEN[1] - 1, SCREEN[0] - 1, 0.3, 0.3)])
    ref = pydicom.dcmread(str(path)).pixel_array
    np.testing.assert_array_equal(read_sweep(path).frames, ref)
    assert np.array_equal(ref, screen) and "note" not in read_sweep(path).meta  # the whole screen: not cropped


def test_pixel_size_from_pixel_spacing_or_the_user_and_refused_without(tmp_path, sweep):
    f = sweep.frames
    p1 = write_us_cine(tmp_path / "ps.dcm", f, pixel_spacing=(0.3, 0.25))  # (sx, sy)
    s = read_sweep(p1)
    assert s.spacing == pytest.approx((0.3, 0.25)) and s.meta["spacing_source"] == "PixelSpacing"
    p2 = write_us_cine(tmp_path / "none.dcm", f)
    with pytest.raises(SweepError, match="none.dcm.*no pixel size.*--pixel-spacing"):
        read_sweep(p2)
    assert read_sweep(p2, spacing=(0.2, 0.2)).spacing == (0.2, 0.2)
    p3 = write_us_cine(tmp_path / "r.dcm", f, regions=[region(0, 0, f.shape[2] - 1, f.shape[1] - 1, 0.3, 0.3)])
    with pytest.raises(SweepError, match="disagrees with the ultrasound region's pixel scale"):
        read_sweep(p3, spacing=(0.5, 0.5))
    assert read_sweep(p3, spacing=(0.3, 0.3)).spacing == pytest.approx((0.3, 0.3))


def test_dual_view_takes_the_largest_tissue_region_and_says_so(tmp_path, sweep):
    screen = _screen(sweep.frames)
    small = region(0, 0, 19, 9, 0.5, 0.5)  # a thumbnail
    flow = _region_of(sweep, data_type=2)  # a colour-flow region over the same pixels: not tissue
    s = read_sweep(write_us_cine(tmp_path / "d.dcm", screen, regions=[small, flow, _region_of(sweep)]))
    assert s.frames.shape == sweep.frames.shape and s.meta["dicom"]["region"]["index"] == 2
    assert "2 2D tissue regions" in s.meta["read_warnings"][0]


def test_time_from_a_frame_time_vector_and_monochrome1_inverted(tmp_path, sweep):
    f = sweep.frames
    reg = [region(0, 0, f.shape[2] - 1, f.shape[1] - 1, 0.3, 0.3)]
    vec = [0.0] + [30.0 + (k % 2) * 5 for k in range(f.shape[0] - 1)]
    s = read_sweep(write_us_cine(tmp_path / "v.dcm", f, regions=reg, frame_time_vector=vec))
    np.testing.assert_allclose(s.timestamps, np.cumsum(vec) / 1000.0)
    path = write_us_cine(tmp_path / "m1.dcm", 255 - f, regions=reg)
    ds = pydicom.dcmread(str(path))
    ds.PhotometricInterpretation = "MONOCHROME1"
    ds.save_as(str(path))
    np.testing.assert_array_equal(read_sweep(path).frames, f)


def test_bad_dicoms_are_refused_naming_the_file(tmp_path, sweep):
    fake = tmp_path / "fake.dcm"
    fake.write_text("not a DICOM at all")
    with pytest.raises(FileFormatError, match="fake.dcm"):
        read_sweep(fake)
    vol = write_us_cine(tmp_path / "vol.dcm", sweep.frames, pixel_spacing=(0.3, 0.3))
    ds = pydicom.dcmread(str(vol))
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.6.2"
    ds.save_as(str(vol))
    with pytest.raises(SweepError, match="vol.dcm: a 3D ultrasound volume"):
        read_sweep(vol)
    with pytest.raises(SweepError, match="calibration= .* DICOM cine loop is untracked"):
        read_sweep(write_us_cine(tmp_path / "c.dcm", sweep.frames, pixel_spacing=(0.3, 0.3)), calibration=np.eye(4))


def test_cli_reconstructs_a_cine_loop_sensorless_and_batch_lists_it(tmp_path, sweep, capsys):
    from dc2core.batch import list_cases
    from dc2core.estimators import LinearMotion

    (tmp_path / "in").mkdir()
    path = write_us_cine(tmp_path / "in" / "cine.dcm", _screen(sweep.frames), regions=[_region_of(sweep)],
                         encoding="jpeg")
    model = LinearMotion(np.array([0, 0, 0.4, 0, 0, 0.0])).save(tmp_path / "lin.json")
    out = tmp_path / "out"
    rc = main(["reconstruct", str(path), "--model", str(model), "--out", str(out), "--no-segmentation",
               "--progress-format", "none"])
    assert rc == 0, capsys.readouterr().err
    r = json.loads((out / "report.json").read_text())
    assert r["pixel_spacing_mm"] == pytest.approx(list(sweep.spacing)) and r["frames"] == sweep.n_frames
    assert r["trajectory"] == "estimated" and (out / "volume.nii.gz").is_file()
    (case,) = list_cases(tmp_path / "in")
    assert case["case"] == "cine" and case["input"] == str(path)
    # a PACS export: files named by UID or IM0001, no extension; its DICOMDIR is not a case
    path.rename(tmp_path / "in" / "1.2.840.113619.2.55.3.2831164357")
    write_us_cine(tmp_path / "in" / "IM0001", sweep.frames, pixel_spacing=(0.3, 0.3))
    write_us_cine(tmp_path / "in" / "DICOMDIR", sweep.frames[:2], pixel_spacing=(0.3, 0.3))
    (tmp_path / "in" / "notes").write_text("not DICOM")
    names = [c["case"] for c in list_cases(tmp_path / "in")]
    assert names == ["1.2.840.113619.2.55.3.2831164357", "IM0001"], names


def _shipped(name):
    """A DICOM written by another tool (dcmtk, GDCM), from the test files the pydicom wheel ships."""
    from pydicom.data import get_testdata_file

    path = get_testdata_file(name, download=False)
    assert path is not None, f"pydicom no longer ships {name}"
    return path


def test_files_written_by_dcmtk_and_gdcm_read_as_pydicom_decodes_them():
    """Multi-frame RGB RLE (dcmtk) and YBR_FULL JPEG baseline (dcmtk): the grey frames are the BT.601
    luma of pydicom's own RGB decode. Their PixelSpacing is a screen capture's 1 mm placeholder:
    flagged, and a given pixel size replaces it."""
    from dc2core.io import require_metric_spacing
    from dc2core.io._common import to_gray

    for name, frames in (("SC_rgb_rle_2frame.dcm", 2), ("SC_rgb_jpeg_dcmtk.dcm", 1)):
        path = _shipped(name)
        rgb = pydicom.dcmread(path).pixel_array.reshape(frames, 100, 100, 3)
        s = read_sweep(path)
        assert s.frames.shape == (frames, 100, 100) and s.meta["spacing_placeholder"]
        np.testing.assert_array_equal(s.frames, np.stack([to_gray(f) for f in rgb]))
        with pytest.raises(SweepError, match="placeholder"):
            require_metric_spacing(s)
        given = read_sweep(path, spacing=(0.2, 0.2))
        assert given.spacing == (0.2, 0.2) and not given.meta["spacing_placeholder"]
