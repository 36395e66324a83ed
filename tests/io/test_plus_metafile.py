"""PLUS sequence metafiles: reading known files, writing, round trips, SimpleITK compatibility."""
from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from hypothesis import HealthCheck, given, settings, strategies as st

from dc2core.errors import OutputExistsError, SweepError
from dc2core.io import read_sweep, write_plus_metafile
from dc2core.sweep import Sweep
from mhafactory import frames_uint8, make_mha, mat_str, plus_fields, rigid

SP = (0.3, 0.2)


def _sweep(dtype=np.uint8, t=4, poses=True, ts=True):
    fr = frames_uint8(t)
    if dtype == np.float32:
        fr = fr.astype(np.float32) / 7.0
    return Sweep(frames=fr, spacing=SP, poses=np.stack([rigid(k) for k in range(t)]) if poses else None,
                 timestamps=np.arange(t) * 0.05 if ts else None, name="case")


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("compress", [True, False])
def test_round_trip(tmp_path, dtype, compress):
    s = _sweep(dtype)
    out = write_plus_metafile(s, tmp_path / "case.igs.mha", compress=compress)
    r = read_sweep(out)
    assert r.frames.dtype == dtype and np.array_equal(r.frames, s.frames)
    np.testing.assert_allclose(r.poses, s.poses, atol=1e-6)
    np.testing.assert_allclose(r.spacing, SP, rtol=1e-9)
    np.testing.assert_allclose(r.timestamps, s.timestamps)
    assert r.name == "case" and r.meta["format"] == "plus-metafile" and r.meta["source"] == str(out)
    assert r.meta["dropped_frames"] == []


def test_untracked_round_trip_and_no_transforms(tmp_path):
    s = _sweep(poses=False, ts=False)
    out = write_plus_metafile(s, tmp_path / "u.seq.mha")
    assert b"Transform =" not in out.read_bytes()
    r = read_sweep(out)
    assert r.poses is None and r.timestamps is None
    assert r.spacing == pytest.approx(SP)


def test_simpleitk_reads_written_file(tmp_path):
    s = _sweep(t=5)
    out = write_plus_metafile(s, tmp_path / "case.igs.mha")
    img = sitk.ReadImage(str(out))
    assert img.GetSize() == (5, 6, 5)  # (W, H, T)
    assert np.array_equal(sitk.GetArrayFromImage(img), s.frames)
    assert img.GetSpacing()[:2] == pytest.approx(SP)


def test_writer_refuses_existing_and_is_atomic(tmp_path):
    p = tmp_path / "case.igs.mha"
    write_plus_metafile(_sweep(), p)
    with pytest.raises(OutputExistsError):
        write_plus_metafile(_sweep(), p)
    write_plus_metafile(_sweep(t=2), p, overwrite=True)
    assert read_sweep(p).n_frames == 2
    assert [f.name for f in tmp_path.iterdir()] == ["case.igs.mha"]


def test_write_masks_beside_is_found_by_auto(tmp_path):
    s = _sweep()
    m = (s.frames > 128).astype(np.uint8)
    write_plus_metafile(s.with_(masks=m), tmp_path / "case.igs.mha", write_masks=True)
    assert (tmp_path / "case_mask.igs.mha").is_file()
    r = read_sweep(tmp_path / "case.igs.mha")
    assert np.array_equal(r.masks, m)
    assert read_sweep(tmp_path / "case.igs.mha", masks=None).masks is None


def test_pixel_scale_taken_out_of_image_to_reference(tmp_path):
    poses = [rigid(k) for k in range(3)]
    fr = frames_uint8(3)
    p = make_mha(tmp_path / "a.igs.mha", fr, plus_fields(poses, (0.4, 0.25)))
    r = read_sweep(p)
    assert r.spacing == pytest.approx((0.4, 0.25))  # ElementSpacing (1 1 1) loses to the transform scale
    np.testing.assert_allclose(r.poses, poses, atol=1e-9)
    np.testing.assert_allclose(r.timestamps, [0, 0.1, 0.2])


def test_spacing_argument_must_agree_with_transform_scale(tmp_path):
    p = make_mha(tmp_path / "a.igs.mha", frames_uint8(3), plus_fields([rigid(k) for k in range(3)], (0.4, 0.25)))
    assert read_sweep(p, spacing=(0.4, 0.25)).spacing == pytest.approx((0.4, 0.25))
    with pytest.raises(SweepError, match="disagrees"):
        read_sweep(p, spacing=(0.5, 0.25))


@pytest.mark.parametrize("orient, expect", [
    ("MF", lambda f: f), ("UF", lambda f: f[:, :, ::-1]), ("MN", lambda f: f[:, ::-1, :]),
    ("UN", lambda f: f[:, ::-1, ::-1]), ("MFA", lambda f: f), ("??", lambda f: f),
])
def test_orientation_flipped_to_mf(tmp_path, orient, expect):
    fr = frames_uint8(2)
    p = make_mha(tmp_path / "o.mha", fr, extra={"UltrasoundImageOrientation": orient})
    r = read_sweep(p, spacing=(1, 1))
    assert np.array_equal(r.frames, expect(fr))
    assert r.meta["orientation"] == orient[:2]


def test_invalid_frames_dropped_and_noted(tmp_path):
    poses = [rigid(k) for k in range(5)]
    ff = plus_fields(poses, SP, status={1: "INVALID", 3: "INVALID"})
    ff[1]["ImageToReferenceTransform"] = mat_str(np.full((4, 4), np.nan))  # garbage in an INVALID frame is ignored
    fr = frames_uint8(5)
    p = make_mha(tmp_path / "d.igs.mha", fr, ff)
    r = read_sweep(p)
    assert r.n_frames == 3 and r.meta["dropped_frames"] == [1, 3]
    assert np.array_equal(r.frames, fr[[0, 2, 4]])
    np.testing.assert_allclose(r.poses, np.stack(poses)[[0, 2, 4]], atol=1e-9)


def test_probe_to_tracker_with_reference_and_calibration(tmp_path):
    t = 3
    ref = rigid(7)
    i2p = rigid(2)
    true = np.stack([rigid(k) for k in range(t)])  # frame_to_reference
    p2t = [ref @ true[k] @ np.linalg.inv(i2p) for k in range(t)]
    ff = [{"ProbeToTrackerTransform": mat_str(p2t[k]), "ProbeToTrackerTransformStatus": "OK",
           "ReferenceToTrackerTransform": mat_str(ref), "ReferenceToTrackerTransformStatus": "OK"}
          for k in range(t)]
    p = make_mha(tmp_path / "p.mha", frames_uint8(t), ff)
    with pytest.raises(SweepError, match="--calibration FILE"):
        read_sweep(p)
    r = read_sweep(p, image_to_probe=i2p, spacing=(0.2, 0.2))
    np.testing.assert_allclose(r.poses, true, atol=1e-9)
    assert r.spacing == (0.2, 0.2)
    assert read_sweep(p, image_to_probe=i2p).spacing == (1.0, 1.0)  # ElementSpacing when no spacing=


def test_per_frame_image_to_probe_is_used(tmp_path):
    t = 3
    i2p = rigid(4)
    true = np.stack([rigid(k) for k in range(t)])
    sc = np.diag([0.3, 0.15, 1, 1])
    ff = [{"ProbeToTrackerTransform": mat_str(true[k] @ np.linalg.inv(i2p)), "ImageToProbeTransform": mat_str(i2p @ sc)}
          for k in range(t)]
    r = read_sweep(make_mha(tmp_path / "q.mha", frames_uint8(t), ff))
    np.testing.assert_allclose(r.poses, true, atol=1e-9)
    assert r.spacing == pytest.approx((0.3, 0.15))


@pytest.mark.parametrize("dtype, msb", [(np.uint16, False), (np.int16, True), (np.int8, False), (np.float32, True)])
def test_element_types_and_byte_order(tmp_path, dtype, msb):
    fr = (frames_uint8(2).astype(np.int16) - (128 if dtype == np.int8 else 0)).astype(dtype)
    from dc2core.io.plus import read_plus_sweep

    p = make_mha(tmp_path / "e.mha", fr, msb=msb)
    r = read_plus_sweep(p, spacing=(1, 1))  # the decoding, before read_sweep's 0..255 scale
    assert r.frames.dtype == np.float32
    np.testing.assert_array_equal(r.frames, fr.astype(np.float32))
    # read_sweep: values within 0..255 stay; int8's negative ones map [lo, hi] onto 0..255
    lo, hi = float(fr.min()), float(fr.max())
    want = fr.astype(np.float32) if lo >= 0 else (fr - lo) * (255.0 / (hi - lo))
    np.testing.assert_allclose(read_sweep(p, spacing=(1, 1)).frames, want, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("compress, raw", [(False, "e.raw"), (True, "e.zraw")])
def test_detached_data_file(tmp_path, compress, raw):
    fr = frames_uint8(3)
    p = make_mha(tmp_path / "e.mhd", fr, compress=compress, raw_name=raw)
    assert np.array_equal(read_sweep(p, spacing=(1, 1)).frames, fr)


def test_single_2d_image_is_one_frame(tmp_path):
    fr = frames_uint8(1)
    p = tmp_path / "one.mha"
    p.write_bytes(b"ObjectType = Image\nNDims = 2\nDimSize = 5 6\nElementType = MET_UCHAR\nElementSpacing = 0.5 0.5\n"
                  b"ElementDataFile = LOCAL\n" + fr.tobytes())
    r = read_sweep(p)
    assert r.frames.shape == (1, 6, 5) and r.spacing == (0.5, 0.5)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(t=st.integers(1, 4), h=st.integers(2, 9), w=st.integers(2, 9),
       sx=st.floats(0.01, 5.0, allow_subnormal=False), sy=st.floats(0.01, 5.0, allow_subnormal=False),
       params=st.lists(st.lists(st.floats(-180, 180, allow_subnormal=False), min_size=6, max_size=6), min_size=4, max_size=4),
       compress=st.booleans(), as_float=st.booleans())
def test_property_round_trip(tmp_path, t, h, w, sx, sy, params, compress, as_float):
    from dc2core.geometry import params_to_matrix

    fr = np.random.default_rng(t * h * w).integers(0, 256, (t, h, w), dtype=np.uint8)
    if as_float:
        fr = fr.astype(np.float32) * np.float32(0.37)
    poses = params_to_matrix(np.array(params[:t]))
    s = Sweep(frames=fr, spacing=(sx, sy), poses=poses, timestamps=np.linspace(0, 1, t))
    p = write_plus_metafile(s, tmp_path / "rt.igs.mha", compress=compress, overwrite=True)
    r = read_sweep(p, masks=None)
    assert np.array_equal(r.frames, fr)
    np.testing.assert_allclose(r.poses, poses, atol=1e-6)
    np.testing.assert_allclose(r.spacing, (sx, sy), rtol=1e-9)


def test_element_spacing_that_disagrees_with_the_transform_scale_is_warned(tmp_path):
    """Transforms written in mm of the image frame (no pixel scale) with ElementSpacing 0.65: PLUS
    takes the transform's 1 mm pixels, and so does DC2, but report.json now says the file disagrees."""
    t = 3
    poses = np.stack([rigid(k) for k in range(t)])
    for name, scale, warned in (("mm.mha", (1.0, 1.0), True), ("px.mha", (0.65, 0.65), False)):
        p = make_mha(tmp_path / name, frames_uint8(t, 160, 20), plus_fields(poses, scale))  # 104 mm deep
        p.write_bytes(p.read_bytes().replace(b"ElementSpacing = 1 1 1", b"ElementSpacing = 0.65 0.65 1", 1))
        s = read_sweep(p)
        assert s.spacing == pytest.approx(scale)
        w = s.meta.get("read_warnings", [])
        assert bool(w) == warned
        if warned:
            assert "ElementSpacing 0.65 x 0.65 mm disagrees" in w[0] and "1 x 1 mm" in w[0]
