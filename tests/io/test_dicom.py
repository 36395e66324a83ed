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
from dc2core.io.dicom import image_frames
from dc2core.simulate.case import simulate_sweep
from dicomfactory import region, write_us_cine, write_us_series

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
    assert r["input_format"] == "dicom" and r["pixel_spacing_source"] == "ultrasound region"
    ds = pydicom.dcmread(str(path), stop_before_pixels=True)
    src = r["source_dicom"]
    assert src["study_instance_uid"] == ds.StudyInstanceUID and src["sop_instance_uid"] == ds.SOPInstanceUID
    text = (out / "report.json").read_text()
    assert str(ds.PatientName) not in text and ds.PatientID not in text  # no patient identity in the outputs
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


# ---- transfer syntaxes, colour layouts and bit depths scanners and converters write ----------------

def _gray(rgb):
    from dc2core.io._common import to_gray

    return np.stack([to_gray(f) for f in rgb])


@pytest.fixture(scope="module")
def odd():
    """Odd-sized frames (an odd pixel-data length, padded) with a distinct colour per channel."""
    rng = np.random.default_rng(7)
    g = (rng.integers(0, 256, (3, 37, 51)) // 2 + np.linspace(0, 127, 51)[None, None]).astype(np.uint8)
    return g, np.stack([g, np.roll(g, 3, 2), 255 - g], -1)


@pytest.mark.parametrize("encoding, colour, planar", [
    ("implicit", False, 0), ("big", False, 0), ("deflate", False, 0), ("jpeg-lossless", False, 0), ("j2k", False, 0),
    ("raw", True, 1), ("big", True, 1), ("implicit", True, 0), ("rle", True, 0), ("jpeg-lossless", True, 0),
    ("j2k", True, 0)])
def test_lossless_transfer_syntaxes_and_colour_by_plane_read_exactly(tmp_path, odd, encoding, colour, planar):
    g, rgb = odd
    frames = rgb if colour else g
    path = write_us_cine(tmp_path / "c.dcm", frames, regions=[region(0, 0, 50, 36, 0.2, 0.2)], encoding=encoding,
                         planar=planar)
    np.testing.assert_array_equal(read_sweep(path).frames, _gray(rgb) if colour else g)


@pytest.mark.parametrize("encoding, photometric", [("jpeg", "YBR_FULL_422"), ("jpeg", "YBR_FULL"), ("jpeg", "RGB"),
                                                   ("j2k-lossy", None)])
def test_lossy_colour_reads_as_pydicom_decodes_it(tmp_path, encoding, photometric):
    t, h, w = 3, 37, 51
    rgb = np.stack([np.broadcast_to(np.linspace(20, 230, w, dtype=np.uint8), (t, h, w)),
                    np.broadcast_to(np.linspace(200, 40, h, dtype=np.uint8)[:, None], (t, h, w)),
                    np.full((t, h, w), 128, np.uint8)], -1)
    path = write_us_cine(tmp_path / "c.dcm", rgb, regions=[region(0, 0, w - 1, h - 1, 0.2, 0.2)], encoding=encoding,
                         photometric=photometric)
    s = read_sweep(path)
    np.testing.assert_array_equal(s.frames, _gray(pydicom.dcmread(str(path)).pixel_array))  # pydicom: RGB
    assert np.abs(s.frames.astype(int) - _gray(rgb).astype(int)).max() <= 2


def test_12_bit_frames_in_16_bits_are_masked_and_scaled(tmp_path, odd):
    g = odd[0]
    wide = (g.astype(np.uint16) * 16) | 0xF000  # 12-bit values, the unused high bits set (old overlay bits)
    for enc in ("raw", "big", "rle"):
        data = wide & 0x0FFF if enc == "rle" else wide  # pydicom's encoder refuses bits above BitsStored
        s = read_sweep(write_us_cine(tmp_path / f"{enc}.dcm", data, regions=[region(0, 0, 50, 36, 0.2, 0.2)],
                                     encoding=enc, bits_stored=12))
        np.testing.assert_allclose(s.frames, g * 16.0 * 255 / 4095, atol=1e-3)  # the 12-bit scale to 0..255


def test_jpeg_ls_and_wide_colour_rle_as_their_references():
    """JPEG-LS (pydicom cannot decode it here) against the uncompressed original; 16- and 32-bit RGB
    RLE, which GDCM decodes with the byte segments mixed up, against pydicom's decode."""
    from dc2core.io.dicom import read_dicom_sweep

    np.testing.assert_array_equal(read_dicom_sweep(_shipped("MR_small_jpeg_ls_lossless.dcm")).frames,
                                  read_dicom_sweep(_shipped("MR_small.dcm")).frames)
    for name in ("SC_rgb_rle_16bit_2frame.dcm", "SC_rgb_rle_32bit.dcm"):
        ref = pydicom.dcmread(_shipped(name)).pixel_array.reshape(-1, 100, 100, 3)
        s = read_dicom_sweep(_shipped(name), spacing=(0.2, 0.2))
        np.testing.assert_allclose(s.frames, _gray(ref), rtol=1e-6)
        assert s.frames[0, 0, 0] == pytest.approx(0.299 * ref.max())  # pure red, where the RGB test pattern has it


# ---- the Sequence of Ultrasound Regions as vendors write it ----------------------------------------

def _us_region(x0, y0, x1, y1, dx, dy, ux=3, uy=3, **kw):
    r = region(x0, y0, x1, y1, dx, dy, **kw)
    r.PhysicalUnitsXDirection, r.PhysicalUnitsYDirection = ux, uy
    return r


def test_doppler_strips_colour_boxes_and_m_mode_regions_are_not_the_tissue(tmp_path):
    f = np.random.default_rng(8).integers(0, 256, (3, 120, 200)).astype(np.uint8)
    bmode = _us_region(10, 5, 139, 94, 0.2, 0.25)
    spectral = _us_region(10, 96, 189, 119, 0.05, 1.5, ux=4, uy=7, data_type=3, spatial=3)  # seconds x cm/s
    flow = _us_region(40, 20, 100, 60, 0.2, 0.25, data_type=2)  # colour box inside the B-mode
    mmode = _us_region(141, 5, 199, 94, 0.05, 0.25, ux=4, uy=3, spatial=2)
    s = read_sweep(write_us_cine(tmp_path / "d.dcm", f, regions=[spectral, flow, mmode, bmode]))
    assert s.meta["dicom"]["region"]["index"] == 3 and s.spacing == pytest.approx((0.2, 0.25))
    np.testing.assert_array_equal(s.frames, f[:, 5:95, 10:140])
    neg = _us_region(10, 5, 139, 94, 0.2, 0.25)
    neg.PhysicalDeltaY = -0.025  # the image's y runs against the region's axis
    assert read_sweep(write_us_cine(tmp_path / "n.dcm", f, regions=[neg])).spacing == pytest.approx((0.2, 0.25))
    with pytest.raises(SweepError, match=r"m.dcm: .*region 0 has units seconds x cm/s, not lengths; region 1 has "
                                         r"units seconds x cm"):
        read_sweep(write_us_cine(tmp_path / "m.dcm", f, regions=[spectral, mmode]))


def test_region_bounds_one_past_the_image_are_clipped_far_outside_are_refused(tmp_path):
    f = np.random.default_rng(9).integers(0, 256, (3, 60, 80)).astype(np.uint8)
    s = read_sweep(write_us_cine(tmp_path / "x.dcm", f, regions=[_us_region(0, 0, 80, 60, 0.2, 0.2)]))  # exclusive
    np.testing.assert_array_equal(s.frames, f)
    assert s.meta["dicom"]["region"]["bounds"] == [0, 0, 79, 59] and "clipped" in s.meta["note"]
    far = [_us_region(0, 0, 159, 119, 0.1, 0.1)]  # the region of the screen before a half-size export
    with pytest.raises(SweepError, match="far.dcm: .*lies outside the 80 x 60 frames.*resized on export"):
        read_sweep(write_us_cine(tmp_path / "far.dcm", f, regions=far))
    s = read_sweep(write_us_cine(tmp_path / "ps.dcm", f, regions=far, pixel_spacing=(0.2, 0.2)))
    assert s.meta["spacing_source"] == "PixelSpacing" and "lies outside" in s.meta["note"]


def test_regions_without_spatial_format_or_data_type(tmp_path):
    f = np.random.default_rng(10).integers(0, 256, (3, 60, 80)).astype(np.uint8)
    r = _us_region(5, 5, 74, 54, 0.2, 0.3)
    del r.RegionSpatialFormat  # cm x cm: a 2D region all the same
    s = read_sweep(write_us_cine(tmp_path / "a.dcm", f, regions=[r]))
    assert s.frames.shape == (3, 50, 70) and s.spacing == pytest.approx((0.2, 0.3))
    unknown = _us_region(5, 5, 74, 54, 0.2, 0.3)
    del unknown.RegionDataType
    flow = _us_region(0, 0, 79, 59, 0.2, 0.3, data_type=2)  # larger, but colour flow
    s = read_sweep(write_us_cine(tmp_path / "b.dcm", f, regions=[flow, unknown]))
    assert s.meta["dicom"]["region"]["index"] == 1 and "read_warnings" not in s.meta


# ---- timing -------------------------------------------------------------------------------------

def test_time_from_cine_rate_display_rate_and_what_is_ignored(tmp_path):
    f = np.random.default_rng(11).integers(0, 256, (4, 30, 40)).astype(np.uint8)
    reg = [region(0, 0, 39, 29, 0.2, 0.2)]

    def stamps(name, **kw):
        return read_sweep(write_us_cine(tmp_path / f"{name}.dcm", f, regions=reg, **kw))

    np.testing.assert_allclose(stamps("c", frame_time_ms=None, attrs={"CineRate": 25}).timestamps, 0.04 * np.arange(4))
    np.testing.assert_allclose(stamps("r", frame_time_ms=None, attrs={"RecommendedDisplayFrameRate": 20}).timestamps,
                               0.05 * np.arange(4))
    np.testing.assert_allclose(stamps("v", frame_time_vector=[33, 30, 40, 30]).timestamps, [0, 0.03, 0.07, 0.1])
    # FrameIncrementPointer names a FrameTimeVector that is not there: the FrameTime is used
    s = stamps("p", frame_time_ms=40.0, attrs={"FrameIncrementPointer": pydicom.tag.Tag(0x0018, 0x1065)})
    np.testing.assert_allclose(s.timestamps, 0.04 * np.arange(4))
    s = stamps("w", frame_time_vector=[0, 30, 30])
    assert s.timestamps is None and "FrameTimeVector (3 values for 4 frames): ignored" in s.meta["note"]


@pytest.mark.filterwarnings("ignore:Invalid value for VR")  # pydicom's own, on reading '4A'
def test_header_values_that_are_not_numbers_are_named(tmp_path):
    f = np.random.default_rng(12).integers(0, 256, (4, 30, 40)).astype(np.uint8)
    reg = [region(0, 0, 39, 29, 0.2, 0.2)]
    p = write_us_cine(tmp_path / "nf.dcm", f, regions=reg)
    p.write_bytes(p.read_bytes().replace(b"IS\x02\x004 ", b"IS\x02\x004A"))  # NumberOfFrames '4A'
    with pytest.raises(FileFormatError, match="nf.dcm: NumberOfFrames '4A' is not a whole number"):
        read_sweep(p)
    p = write_us_cine(tmp_path / "ft.dcm", f, regions=reg, frame_time_ms=33.0)
    p.write_bytes(p.read_bytes().replace(b"DS\x04\x0033.0", b"DS\x04\x003x.0"))  # FrameTime '3x.0'
    s = read_sweep(p)
    assert s.timestamps is None and "FrameTime is not a number" in s.meta["note"]
    assert read_sweep(write_us_cine(tmp_path / "sp.dcm", f, regions=reg, attrs={"NumberOfFrames": " 4 "})).n_frames == 4


# ---- truncated and odd files ----------------------------------------------------------------------

def test_truncated_pixel_data_is_refused_not_padded(tmp_path):
    f = np.random.default_rng(13).integers(0, 256, (4, 60, 80)).astype(np.uint8)
    reg = [region(0, 0, 79, 59, 0.2, 0.2)]
    p = write_us_cine(tmp_path / "cut.dcm", f, regions=reg)
    p.write_bytes(p.read_bytes()[:-5000])  # an interrupted copy
    with pytest.raises(FileFormatError, match=r"cut.dcm: the pixel data holds 14200 bytes.*need 19200: the file is "
                                              r"truncated.*2 whole frames"):
        read_sweep(p)
    with pytest.raises(FileFormatError, match="five.dcm: .*5 frames of 80 x 60.*truncated"):
        read_sweep(write_us_cine(tmp_path / "five.dcm", f, regions=reg, attrs={"NumberOfFrames": 5}))
    with pytest.raises(FileFormatError, match="j.dcm: cannot decode .*JPEG Baseline.*4 fragment.*NumberOfFrames says"):
        read_sweep(write_us_cine(tmp_path / "j.dcm", f, regions=reg, encoding="jpeg", attrs={"NumberOfFrames": 5}))
    p = write_us_cine(tmp_path / "jcut.dcm", f, regions=reg, encoding="jpeg")
    p.write_bytes(p.read_bytes()[:-3000])
    with pytest.raises(FileFormatError, match="jcut.dcm: cannot decode .*truncated"):
        read_sweep(p)


def test_video_transfer_syntaxes_are_refused_saying_so(tmp_path):
    from pydicom.encaps import encapsulate

    f = np.zeros((4, 30, 40), np.uint8)
    p = write_us_cine(tmp_path / "h264.dcm", f, regions=[region(0, 0, 39, 29, 0.2, 0.25)], encoding="jpeg")
    ds = pydicom.dcmread(str(p))
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.102"  # MPEG-4 AVC/H.264 High Profile
    ds.PixelData = encapsulate([b"\x00\x00\x00\x01" + bytes(200)])
    ds.save_as(str(p))
    with pytest.raises(FileFormatError, match=r"h264.dcm: the loop is stored as a video stream \(MPEG-4 AVC/H.264.*"
                                              r"--pixel-spacing 0.2 0.25"):
        read_sweep(p)


def test_files_without_preamble_or_file_meta_and_without_a_dcm_name(tmp_path):
    f = np.random.default_rng(14).integers(0, 256, (3, 30, 40)).astype(np.uint8)
    reg = [region(0, 0, 39, 29, 0.2, 0.2)]
    for name, kw in (("bare.dcm", {"file_meta": False}), ("IM000001", {"file_meta": False}), ("IM000002", {})):
        p = write_us_cine(tmp_path / name, f, regions=reg, preamble=False, **kw)
        assert p.read_bytes()[128:132] != b"DICM"
        np.testing.assert_array_equal(read_sweep(p).frames, f)


def test_a_bare_dataset_in_explicit_vr_is_read_not_called_truncated(tmp_path):
    """A bare dataset (no preamble, no File Meta) written in explicit VR little endian: nothing
    names its transfer syntax, the element headers do. Its Pixel Data length is read as explicit VR
    (a 2-byte VR and a 4-byte length), not as the implicit 4-byte length (the VR letters 'OB')."""
    from pydicom.dataset import FileMetaDataset

    f = np.random.default_rng(16).integers(0, 256, (4, 200, 160)).astype(np.uint8)  # 128000 bytes of pixels
    src = write_us_cine(tmp_path / "src.dcm", f, regions=[region(0, 0, 159, 199, 0.2, 0.2)])
    ds = pydicom.dcmread(src)
    ds.file_meta, ds.preamble = FileMetaDataset(), None
    for name in ("bare-explicit.dcm", "IM000003"):
        p = tmp_path / name
        ds.save_as(str(p), enforce_file_format=False, implicit_vr=False, little_endian=True)
        assert p.read_bytes()[:2] == b"\x08\x00"
        np.testing.assert_array_equal(read_sweep(p).frames, f)
    # a truncated one is still refused as such
    cut = tmp_path / "cut.dcm"
    cut.write_bytes((tmp_path / "bare-explicit.dcm").read_bytes()[:-40000])
    with pytest.raises(FileFormatError, match=r"cut.dcm: the pixel data holds 88000 bytes.*truncated"):
        read_sweep(cut)


def test_a_dicomdir_is_refused_naming_the_files_it_lists(tmp_path):
    from pydicom.fileset import FileSet

    f = np.random.default_rng(15).integers(0, 256, (3, 30, 40)).astype(np.uint8)
    src = write_us_cine(tmp_path / "src.dcm", f, regions=[region(0, 0, 39, 29, 0.2, 0.2)],
                        attrs={"StudyDate": "20240611", "StudyTime": "1100", "StudyID": "1", "SeriesNumber": 1,
                               "InstanceNumber": 1})
    fs = FileSet()
    fs.add(str(src))
    fs.write(str(tmp_path / "disc"))
    listed = r"it lists 1 image files: .*disc/PT000000/ST000000/SE000000/IM000000 \(Ultrasound Multi-frame"
    with pytest.raises(FileFormatError, match="disc/DICOMDIR: a DICOMDIR .*not an image.*" + listed):
        read_sweep(tmp_path / "disc" / "DICOMDIR")
    with pytest.raises(FileFormatError, match="disc: holds a DICOMDIR.*" + listed):
        read_sweep(tmp_path / "disc")
    np.testing.assert_array_equal(read_sweep(tmp_path / "disc/PT000000/ST000000/SE000000/IM000000").frames, f)


def test_large_colour_loops_are_not_copied_whole_again(tmp_path):
    """Colour is made grey from GDCM's own buffer, cropped first: no second full-size colour copy."""
    import tracemalloc

    f = np.random.default_rng(16).integers(0, 256, (40, 240, 320)).astype(np.uint8)
    path = write_us_cine(tmp_path / "big.dcm", f, regions=[region(20, 20, 299, 219, 0.2, 0.2)], rgb=True)
    tracemalloc.start()
    s = read_sweep(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    np.testing.assert_array_equal(s.frames, f[:, 20:220, 20:300])
    assert peak < 2 * s.frames.nbytes + f.nbytes  # numpy's allocations: the grey result, not the colour ones


# ---- a folder of single-frame files (one file a frame) ---------------------------------------------

def test_a_folder_of_single_frame_files_reads_as_one_loop_in_instance_order(tmp_path):
    f = np.random.default_rng(17).integers(0, 256, (6, 40, 50)).astype(np.uint8)
    reg = [region(5, 5, 44, 34, 0.2, 0.3)]
    names = ["IM3", "IM1", "IM10", "IM2", "IM5", "IM4"]  # file names out of frame order, no extension (a disc)
    write_us_series(tmp_path / "a", f, regions=reg, names=names)
    s = read_sweep(tmp_path / "a")
    np.testing.assert_array_equal(s.frames, f[:, 5:35, 5:45])
    np.testing.assert_allclose(s.timestamps, 0.05 * np.arange(6), atol=1e-6)  # across a minute and an hour
    assert s.spacing == pytest.approx((0.2, 0.3)) and s.name == "a" and s.poses is None
    assert s.meta["format"] == "dicom-series" and s.meta["dicom"]["sorted_by"] == "InstanceNumber"
    write_us_series(tmp_path / "b", f, regions=reg, names=names, instance=False, times="content")
    s = read_sweep(tmp_path / "b")
    np.testing.assert_array_equal(s.frames, f[:, 5:35, 5:45])
    assert s.meta["dicom"]["sorted_by"] == "ContentTime"
    write_us_series(tmp_path / "c", f, regions=reg, instance=False, times=None)
    s = read_sweep(tmp_path / "c")
    assert s.timestamps is None and "file-name order" in s.meta["note"]
    np.testing.assert_array_equal(s.frames, f[:, 5:35, 5:45])


def test_mixed_folders_of_dicom_files_are_refused_naming_what_differs(tmp_path):
    f = np.random.default_rng(18).integers(0, 256, (4, 40, 50)).astype(np.uint8)
    reg = [region(0, 0, 49, 39, 0.2, 0.2)]
    write_us_series(tmp_path / "two", f[:2], regions=reg)
    write_us_series(tmp_path / "two", f[2:], regions=reg, names=["X1.dcm", "X2.dcm"])
    with pytest.raises(SweepError, match=r"two: holds 2 DICOM series .*2 file\(s\), e.g. IMG0001.dcm.*X1.dcm"):
        read_sweep(tmp_path / "two")
    deeper = pydicom.sequence.Sequence([region(0, 0, 49, 39, 0.3, 0.3)])
    write_us_series(tmp_path / "zoom", f, regions=reg, attrs={2: {"SequenceOfUltrasoundRegions": deeper}})
    with pytest.raises(SweepError, match=r"zoom: frame 2 \(IMG0003.dcm\) has pixel size 0.3 x 0.3 mm.*depth or zoom"):
        read_sweep(tmp_path / "zoom")
    (tmp_path / "loops").mkdir()
    write_us_cine(tmp_path / "loops" / "cine.dcm", f, regions=reg)
    with pytest.raises(SweepError, match=r"loops: holds multi-frame DICOM files \(cine loops: cine.dcm\)"):
        read_sweep(tmp_path / "loops")
    write_us_series(tmp_path / "size", f[:2], regions=reg)
    write_us_cine(tmp_path / "size" / "IMG0003.dcm", np.zeros((1, 30, 50), np.uint8), number_of_frames=False,
                  regions=[region(0, 0, 49, 29, 0.2, 0.2)], attrs={"InstanceNumber": 3, "SeriesInstanceUID":
                  pydicom.dcmread(str(tmp_path / "size" / "IMG0001.dcm")).SeriesInstanceUID})
    with pytest.raises(SweepError, match=r"size: frame 2 \(IMG0003.dcm\) is 50 x 30 pixels"):
        read_sweep(tmp_path / "size")


def test_batch_lists_a_subfolder_holding_a_dicom_series(tmp_path, sweep):
    from dc2core.batch import list_cases
    from dicomfactory import write_us_series

    write_us_series(tmp_path / "patient7" / "series2", _screen(sweep.frames[:4]), regions=[_region_of(sweep)])
    write_us_series(tmp_path / "loop", _screen(sweep.frames[:4]), regions=[_region_of(sweep)])
    (tmp_path / "pngs").mkdir()  # a folder of frame images is not listed (it needs --pixel-spacing per row)
    import cv2

    cv2.imwrite(str(tmp_path / "pngs" / "f0.png"), sweep.frames[0])
    (case,) = list_cases(tmp_path)  # patient7/ holds a folder, not DICOM files: not a case itself
    assert case["case"] == "loop" and case["input"] == str(tmp_path / "loop")
    assert read_sweep(case["input"]).n_frames == 4


def test_batch_on_a_cd_export_takes_the_cine_loops_its_dicomdir_indexes(tmp_path, sweep):
    """A CD / PACS export as pydicom's FileSet writes one (DICOMDIR + PT*/ST*/SE*/IM* files, no
    extensions): the US Multi-frame loops it indexes are the cases; single frames and other
    modalities are not; the folder and the DICOMDIR itself give the same cases."""
    from pydicom.fileset import FileSet

    from dc2core.batch import list_cases
    from dicomfactory import write_us_series

    staged = tmp_path / "staged"
    staged.mkdir()
    loops = [write_us_cine(staged / f"loop{k}.dcm", _screen(sweep.frames[:5]), regions=[_region_of(sweep)])
             for k in range(2)]
    single = write_us_series(staged / "frames", _screen(sweep.frames[:1]), regions=[_region_of(sweep)])[0]
    def export(files, to):
        fs = FileSet()
        for f in files:
            ds = pydicom.dcmread(str(f))
            ds.PatientID, ds.StudyDate, ds.StudyTime, ds.StudyID = "DC2TEST", "20261225", "090000", "1"
            ds.SeriesNumber, ds.InstanceNumber = 1, 1
            fs.add(ds)
        fs.write(to)
        return to

    cd = export([*loops, single], tmp_path / "cd")
    cases = list_cases(cd)
    assert len(cases) == 2 and all(c["case"].startswith("PT") and "_IM" in c["case"] for c in cases)
    assert [c["case"] for c in list_cases(cd / "DICOMDIR")] == [c["case"] for c in cases]
    frames = sorted(read_sweep(c["input"]).n_frames for c in cases)
    assert frames == [5, 5]
    from dc2core.errors import DC2Error

    with pytest.raises(DC2Error, match="DICOMDIR: its DICOMDIR lists no ultrasound cine loop"):
        list_cases(export([single], tmp_path / "cd2"))


def test_batch_recursive_on_a_scanner_export_without_dicomdir(tmp_path, sweep, capsys):
    """A USB / PACS export with no DICOMDIR: PATIENT/STUDY/SERIES folders, the cine loops beside
    single-frame stills and a report. `dc2 batch --recursive` takes the loops (named by their path)
    and a series of single frames, not the stills; OUT inside the source is not searched; without
    --recursive the error says where the sweeps are."""
    from dc2core.batch import list_cases
    from dc2core.errors import DC2Error
    from dc2core.estimators import LinearMotion

    src = tmp_path / "export"
    se1 = src / "PAT00001" / "STU00001" / "SER00001"
    se1.mkdir(parents=True)
    loop = write_us_cine(se1 / "IMG00001", _screen(sweep.frames), regions=[_region_of(sweep)], encoding="rle")
    still = write_us_cine(se1 / "IMG00002", _screen(sweep.frames[:1]), regions=[_region_of(sweep)],
                          number_of_frames=False)
    ds = pydicom.dcmread(str(still))
    del ds.PixelData, ds.Rows, ds.Columns  # a structured report beside them: no image
    ds.save_as(se1 / "IMG00003")
    series = src / "PAT00001" / "STU00001" / "SER00002"
    write_us_series(series, _screen(sweep.frames[:6]), regions=[_region_of(sweep)], names=[f"IMG{k:05d}" for k in range(6)])
    with pytest.raises(DC2Error, match="--recursive searches them"):
        list_cases(src)
    cases = list_cases(src, recursive=True)
    assert [(c["case"], c["input"]) for c in cases] == [
        ("PAT00001__STU00001__SER00001__IMG00001", str(loop)), ("PAT00001__STU00001__SER00002", str(series))]
    assert image_frames(loop) == sweep.n_frames and image_frames(still) == 1 and image_frames(se1 / "IMG00003") == 0
    model = LinearMotion(np.array([0, 0, 0.4, 0, 0, 0.0])).save(tmp_path / "lin.json")
    out = src / "dc2-out"  # inside the source: a second run must not take its outputs for sweeps
    for run in range(2):
        rc = main(["batch", str(src), "--out", str(out), "--recursive", "--model", str(model), "--no-segmentation",
                   "--progress-format", "none"])
        assert rc == 0, capsys.readouterr().err
        assert capsys.readouterr().out.startswith("dc2 batch: 0 done, 2 already done" if run else "dc2 batch: 2 done")
    rows = (out / "manifest.csv").read_text().splitlines()
    assert len(rows) == 3 and all(",ok," in r for r in rows[1:])
    r = json.loads((out / "PAT00001__STU00001__SER00001__IMG00001" / "report.json").read_text())
    assert r["frames"] == sweep.n_frames and r["input_format"] == "dicom"
    assert json.loads((out / "PAT00001__STU00001__SER00002" / "report.json").read_text())["frames"] == 6


def test_batch_recursive_does_not_take_a_folder_of_sweeps_with_a_still_for_a_series(tmp_path, sweep):
    """A visit's folder that holds a sweep beside a DICOM still (a screenshot) is not a single-frame
    series: its sweep is the case, the still is not; a patient's still beside its study folders does
    not hide them; a source folder that is itself a series is one case, not one per frame; an MRI's
    CD export (a DICOMDIR without cine loops) below the source gives no case instead of refusing all."""
    from pydicom.fileset import FileSet

    from dc2core.batch import list_cases
    from dc2core.io import write_plus_metafile

    visit = tmp_path / "src" / "P01" / "visit1"
    visit.mkdir(parents=True)
    write_plus_metafile(sweep.with_(frames=sweep.frames[:4], poses=sweep.poses[:4], masks=None,
                                    timestamps=None), visit / "sweep.igs.mha")
    write_us_cine(visit / "screenshot.dcm", _screen(sweep.frames[:1]), regions=[_region_of(sweep)],
                  number_of_frames=False)
    write_us_cine(tmp_path / "src" / "P01" / "IM0009", _screen(sweep.frames[:1]), regions=[_region_of(sweep)],
                  number_of_frames=False)
    mri = write_us_cine(tmp_path / "staged.dcm", _screen(sweep.frames[:1]), regions=[_region_of(sweep)],
                        number_of_frames=False)
    fs = FileSet()
    ds = pydicom.dcmread(str(mri))
    ds.PatientID, ds.StudyDate, ds.StudyTime, ds.StudyID, ds.SeriesNumber, ds.InstanceNumber = (
        "DC2", "20261225", "090000", "1", 1, 1)
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4"  # MR Image Storage
    ds.Modality = "MR"
    fs.add(ds)
    fs.write(tmp_path / "src" / "P01" / "mri_cd")
    assert [(c["case"], c["input"]) for c in list_cases(tmp_path / "src", recursive=True)] == [
        ("P01__visit1__sweep", str(visit / "sweep.igs.mha"))]
    series = tmp_path / "SER00002"
    write_us_series(series, _screen(sweep.frames[:5]), regions=[_region_of(sweep)],
                    names=[f"IMG{k:05d}" for k in range(5)])
    for recursive in (False, True):
        assert [(c["case"], c["input"]) for c in list_cases(series, recursive=recursive)] == [
            ("SER00002", str(series))]


def test_a_broken_dicom_file_beside_cine_loops_stays_a_case(tmp_path, sweep):
    """Stills and reports beside cine loops are not cases, but a file that cannot be read as DICOM is
    not dropped for that: it stays a case, whose manifest row says what is wrong with it."""
    from dc2core.batch import list_cases

    write_us_cine(tmp_path / "loop.dcm", _screen(sweep.frames[:4]), regions=[_region_of(sweep)])
    write_us_cine(tmp_path / "still.dcm", _screen(sweep.frames[:1]), regions=[_region_of(sweep)],
                  number_of_frames=False)
    (tmp_path / "broken.dcm").write_bytes(b"\0" * 128 + b"DICM" + b"\x02\x00\x10\x00UI\xff\x00garbage")
    assert image_frames(tmp_path / "broken.dcm") == -1
    assert [c["case"] for c in list_cases(tmp_path)] == ["broken", "loop"]
    with pytest.raises(FileFormatError, match="broken.dcm"):
        read_sweep(tmp_path / "broken.dcm", masks=None)
