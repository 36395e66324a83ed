"""PLUS .igs.nrrd sequences: PLUS's layouts, statuses, orientation, detection, DC2's writer."""
from __future__ import annotations

import numpy as np
import pytest

from dc2core.errors import FileFormatError, OutputExistsError, SweepError
from dc2core.io import read_sweep, write_plus_metafile, write_plus_nrrd
from dc2core.io.read import detect_format
from dc2core.sweep import Sweep
from mhafactory import (device_set_xml, frames_uint8, make_mha, make_nrrd, make_plus_nrrd, mat_str, plus_fields,
                        rigid, sheared_calibration)

SP = (0.3, 0.2)


def _probe_fields(t, status=None):
    """ProbeToTracker + ReferenceToTracker per frame, the probe at rigid(k) in the Reference."""
    ref = rigid(7)
    out = []
    for k in range(t):
        p2t = ref @ rigid(k)
        out.append({"ProbeToTrackerTransform": mat_str(p2t),
                    "ProbeToTrackerTransformStatus": (status or {}).get(k, "OK"),
                    "ReferenceToTrackerTransform": mat_str(ref), "ReferenceToTrackerTransformStatus": "OK",
                    "Timestamp": f"{10 + 0.1 * k:.6f}", "Status": "OK"})
    return out


@pytest.mark.parametrize("space3d", [False, True])
@pytest.mark.parametrize("compress", [False, True])
def test_plus_layouts_read_like_the_metafile(tmp_path, space3d, compress):
    fr = frames_uint8(4, 6, 5)
    ff = plus_fields([rigid(k) for k in range(4)], SP)
    n = make_plus_nrrd(tmp_path / "a.igs.nrrd", fr, [{**f, "Status": "OK"} for f in ff], space3d=space3d,
                       compress=compress)
    m = make_mha(tmp_path / "a.igs.mha", fr, [{**f, "ImageStatus": "OK"} for f in ff])
    assert detect_format(n) == "plus-nrrd"
    a, b = read_sweep(n), read_sweep(m)
    assert a.meta["format"] == "plus-nrrd" and np.array_equal(a.frames, b.frames)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-12)
    assert a.spacing == pytest.approx(SP) and a.name == "a"
    np.testing.assert_allclose(a.timestamps, b.timestamps)


def test_statuses_drop_frames_as_plus_does(tmp_path):
    cal = sheared_calibration()
    xml = device_set_xml(tmp_path / "devset.xml", cal)
    ff = _probe_fields(5, status={1: "INVALID"})
    ff[3]["Status"] = "INVALID"  # PLUS's NRRD image status field
    ff[4]["ProbeToTrackerTransformStatus"] = "OUT_OF_VIEW"
    fr = frames_uint8(5, 6, 5)
    s = read_sweep(make_plus_nrrd(tmp_path / "d.igs.nrrd", fr, ff), calibration=xml)
    assert s.meta["dropped_frames"] == [1, 3, 4] and np.array_equal(s.frames, fr[[0, 2]])
    np.testing.assert_allclose(s.poses, np.stack([rigid(0), rigid(2)]) @ read_sweep_cal_rigid(xml), atol=1e-9)
    assert "as PLUS's VolumeReconstructor skips them" in s.meta["note"]
    assert s.meta["world"] == "Reference" and s.image_affine is not None


def read_sweep_cal_rigid(xml):
    from dc2core.io import read_calibration

    return read_calibration(xml).rigid


@pytest.mark.parametrize("orient, expect", [("MF", lambda f: f), ("UN", lambda f: f[:, ::-1, ::-1]),
                                            ("MFA", lambda f: f), ("UF", lambda f: f[:, :, ::-1])])
def test_orientation_handled_as_in_a_metafile(tmp_path, orient, expect):
    fr = frames_uint8(3, 6, 5)
    s = read_sweep(make_plus_nrrd(tmp_path / "o.igs.nrrd", fr, orientation=orient, spacing=SP))
    assert np.array_equal(s.frames, expect(fr)) and s.meta["orientation"] == orient[:2]
    with pytest.raises(FileFormatError, match="UltrasoundImageOrientation"):
        read_sweep(make_plus_nrrd(tmp_path / "x.igs.nrrd", fr, orientation="XY"))


def test_one_frame_file_is_one_frame_and_a_sweep_needs_two(tmp_path):
    fr = frames_uint8(1, 6, 5)
    s = read_sweep(make_plus_nrrd(tmp_path / "one.igs.nrrd", fr, spacing=SP))
    assert s.n_frames == 1 and np.array_equal(s.frames, fr)
    with pytest.raises(SweepError, match="a sweep needs at least 2 frames, the sweep has 1"):
        s.require_frames(2, why="a sweep")
    # the Slicer reader takes a one-frame NRRD too (it used to say "expected a 3- or 4-dimensional ...")
    sl = make_nrrd(tmp_path / "one.seq.nrrd", fr[0].T.copy(), kinds="domain domain",
                   directions="(0.3,0,0) (0,0.2,0)")
    assert read_sweep(sl).n_frames == 1


def test_detection_is_by_content_not_by_name(tmp_path):
    fr = frames_uint8(3, 6, 5)
    plus_named_seq = make_plus_nrrd(tmp_path / "p.seq.nrrd", fr, spacing=SP)
    slicer = make_nrrd(tmp_path / "s.seq.nrrd", np.transpose(fr, (2, 1, 0))[:, :, None, :].copy(),
                       kinds="domain domain domain list", directions="(0.3,0,0) (0,0.2,0) (0,0,1) none")
    assert detect_format(plus_named_seq) == "plus-nrrd" and detect_format(slicer) == "slicer-seq-nrrd"
    assert np.array_equal(read_sweep(plus_named_seq).frames, read_sweep(slicer).frames)


def test_colour_frames_become_grey(tmp_path):
    rgb = np.random.default_rng(3).integers(0, 256, (3, 2, 6, 5, 3), dtype=np.uint8)[:, 0]  # (T, H, W, C)
    t, h, w, c = rgb.shape
    p = tmp_path / "c.igs.nrrd"
    hdr = (f"NRRD0004\ndimension: 4\nencoding: raw\nendian: little\nkinds: vector domain domain list\n"
           f"sizes: {c} {w} {h} {t}\nspace dimension: 2\nspace directions: none (0.3,0) (0,0.2) none\n"
           "type: uint8\nultrasound image orientation:=MF\n\n")
    p.write_bytes(hdr.encode() + rgb.tobytes())
    grey = read_sweep(p).frames
    expect = np.clip(np.rint(rgb.astype(float) @ [0.299, 0.587, 0.114]), 0, 255).astype(np.uint8)
    assert np.array_equal(grey, expect)


@pytest.mark.parametrize("bad, words", [
    ("kinds: domain domain domain list\nsizes: 5 6 2 3", "frames must be 2-D"),
    ("kinds: domain list list\nsizes: 5 6 3", "at most one list"),
])
def test_bad_layouts_name_the_file(tmp_path, bad, words):
    p = tmp_path / "b.igs.nrrd"
    n = int(np.prod([int(v) for v in bad.split("sizes: ")[1].split()]))
    p.write_bytes((f"NRRD0004\ndimension: {len(bad.split('sizes: ')[1].split())}\nencoding: raw\n{bad}\n"
                   "type: uint8\nultrasound image orientation:=MF\n\n").encode() + b"\0" * n)
    with pytest.raises(FileFormatError, match=words) as info:
        read_sweep(p, spacing=SP)
    assert "b.igs.nrrd" in str(info.value)


@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_round_trip_through_dc2s_writer(tmp_path, compress, dtype):
    fr = frames_uint8(4, 6, 5)
    fr = fr if dtype == np.uint8 else fr.astype(np.float32) / 3
    cal = read_sweep_cal(tmp_path)
    s = Sweep(frames=fr, spacing=cal.spacing, poses=np.stack([rigid(k) for k in range(4)]),
              timestamps=np.arange(4) * 0.05, name="case", image_affine=cal.sweep_image_affine)
    out = write_plus_nrrd(s, tmp_path / "case.igs.nrrd", compress=compress)
    r = read_sweep(out)
    assert r.meta["format"] == "plus-nrrd" and r.frames.dtype == dtype and np.array_equal(r.frames, fr)
    np.testing.assert_allclose(r.pixel_to_world(), s.pixel_to_world(), atol=1e-9)  # the full affine comes back
    np.testing.assert_allclose(r.poses, s.poses, atol=1e-9)
    np.testing.assert_allclose(r.image_affine, s.image_affine, atol=1e-12)
    np.testing.assert_allclose(r.timestamps, s.timestamps)
    mha = read_sweep(write_plus_metafile(s, tmp_path / "case.igs.mha"))  # the metafile writer agrees
    np.testing.assert_allclose(mha.pixel_to_world(), r.pixel_to_world(), atol=1e-9)
    with pytest.raises(OutputExistsError):
        write_plus_nrrd(s, out)
    with pytest.raises(FileFormatError, match="must end in .nrrd"):
        write_plus_nrrd(s, tmp_path / "case.nhdr")


def read_sweep_cal(tmp_path):
    from dc2core.io import read_calibration

    return read_calibration(device_set_xml(tmp_path / "devset.xml", sheared_calibration()))


def test_writer_one_frame_and_masks(tmp_path):
    fr = frames_uint8(1, 6, 5)
    s = Sweep(frames=fr, spacing=SP, masks=(fr > 100).astype(np.uint8), name="one")
    out = write_plus_nrrd(s, tmp_path / "one.igs.nrrd", write_masks=True)
    assert b"dimension: 2\n" in out.read_bytes()[:300]
    r = read_sweep(out)
    assert r.n_frames == 1 and np.array_equal(r.masks, s.masks) and r.spacing == pytest.approx(SP)


def test_simpleitk_and_pynrrd_read_dc2s_nrrd(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    fr = frames_uint8(3, 6, 5)
    out = write_plus_nrrd(Sweep(frames=fr, spacing=SP, poses=np.stack([rigid(k) for k in range(3)])),
                          tmp_path / "x.igs.nrrd")
    data, header = nrrd.read(str(out), index_order="C")
    assert np.array_equal(data, fr) and header["Seq_Frame0002_ImageToReferenceTransformStatus"] == "OK"
