"""The PLUS transform chain (Image -> Probe -> Tracker -> Reference), statuses, world frames, spacing."""
from __future__ import annotations

import numpy as np
import pytest

from dc2core.errors import SweepError
from dc2core.io import read_calibration, read_sweep, require_metric_spacing
from dc2core.io.plus_chain import split_transform_name
from mhafactory import (device_set_xml, frames_uint8, make_mha, make_nrrd, mat_str, plus_fields, rigid,
                        sheared_calibration)

T = 4
REF = rigid(7)


def _fields(status=None, ref_status=None, extra=None):
    out = []
    for k in range(T):
        ff = {"ProbeToTrackerTransform": mat_str(REF @ rigid(k)),
              "ProbeToTrackerTransformStatus": (status or {}).get(k, "OK"),
              "ReferenceToTrackerTransform": mat_str(REF),
              "ReferenceToTrackerTransformStatus": (ref_status or {}).get(k, "OK"),
              "StylusToTrackerTransform": mat_str(rigid(9)), "StylusToTrackerTransformStatus": "INVALID",
              "Timestamp": str(0.1 * k), "ImageStatus": "OK"}
        ff.update((extra or {}).get(k, {}))
        out.append(ff)
    return out


@pytest.fixture()
def files(tmp_path):
    cal = sheared_calibration()
    phantom_to_ref = rigid(3)
    xml = device_set_xml(tmp_path / "devset.xml", cal, others=[("Phantom", "Reference", phantom_to_ref)])
    return tmp_path, cal, xml, phantom_to_ref


def test_transform_names_split_as_plus_does():
    assert split_transform_name("ProbeToTracker") == ("Probe", "Tracker")
    assert split_transform_name("ToolToTracker") == ("Tool", "Tracker")  # the first "To" is not followed by a capital
    assert split_transform_name("StylusTipToStylus") == ("StylusTip", "Stylus")
    assert split_transform_name("ImageToProbeToTracker") is None and split_transform_name("Image") is None


def test_reference_world_and_other_worlds(files):
    d, cal, xml, p2r = files
    p = make_mha(d / "r.igs.mha", frames_uint8(T), _fields())
    c = read_calibration(xml)
    s = read_sweep(p, calibration=xml)
    probe = np.stack([rigid(k) for k in range(T)])  # probe_to_reference
    np.testing.assert_allclose(s.poses, probe @ c.rigid, atol=1e-9)
    assert s.meta["world"] == "Reference" and "Stylus" not in s.meta["pose_source"]  # INVALID stylus: irrelevant
    tr = read_sweep(p, calibration=xml, reference="Tracker")
    np.testing.assert_allclose(tr.poses, REF @ probe @ c.rigid, atol=1e-9)
    ph = read_sweep(p, calibration=xml, reference="phantom")  # through the device set's PhantomToReference
    np.testing.assert_allclose(ph.poses, np.linalg.inv(p2r) @ probe @ c.rigid, atol=1e-9)
    assert ph.meta["world"] == "Phantom"
    with pytest.raises(SweepError, match="no transform chain from Image to Stage"):
        read_sweep(p, calibration=xml, reference="Stage")


def test_invalid_chain_statuses_drop_frames_other_tools_do_not(files):
    d, _, xml, _ = files
    p = make_mha(d / "i.igs.mha", frames_uint8(T), _fields(status={1: "INVALID"}, ref_status={2: "MISSING"}))
    s = read_sweep(p, calibration=xml)
    assert s.meta["dropped_frames"] == [1, 2] and s.n_frames == 2
    assert "ProbeToTracker, ReferenceToTracker" in s.meta["note"]
    np.testing.assert_allclose(s.timestamps, [0.0, 0.3])
    tr = read_sweep(p, calibration=xml, reference="Tracker")  # ReferenceToTracker is then not on the chain
    assert tr.meta["dropped_frames"] == [1]
    bad = make_mha(d / "b.igs.mha", frames_uint8(T), _fields(status=dict.fromkeys(range(T), "INVALID")))
    with pytest.raises(SweepError, match="all transforms INVALID"):
        read_sweep(bad, calibration=xml)
    assert read_sweep(bad, calibration=xml, tracking="optional").poses is None


def test_calibration_wins_over_a_per_frame_image_to_probe(files):
    d, cal, xml, _ = files
    other = {k: {"ImageToProbeTransform": mat_str(rigid(1) @ np.diag([0.5, 0.5, 1, 1]))} for k in range(T)}
    p = make_mha(d / "c.igs.mha", frames_uint8(T), _fields(extra=other))
    s = read_sweep(p, calibration=xml)
    assert s.spacing == pytest.approx(read_calibration(xml).spacing)
    assert "the file's ImageToProbeTransform is ignored: the calibration gives ImageToProbe" in s.meta["note"]
    assert read_sweep(p).spacing == pytest.approx((0.5, 0.5))  # without a calibration the file's is used


def test_spacing_and_calibration_must_agree(files):
    d, cal, xml, _ = files
    p = make_mha(d / "s.igs.mha", frames_uint8(T), _fields())
    c = read_calibration(xml)
    assert read_sweep(p, calibration=xml, spacing=c.spacing).spacing == pytest.approx(c.spacing)
    with pytest.raises(SweepError, match="disagrees with the calibration pixel scale"):
        read_sweep(p, calibration=xml, spacing=(0.2, 0.2))
    with pytest.raises(SweepError, match="not both"):
        read_sweep(p, calibration=xml, image_to_probe=rigid(1))


def test_untracked_file_takes_spacing_and_affine_from_the_calibration(files):
    d, cal, xml, _ = files
    p = make_mha(d / "u.igs.mha", frames_uint8(T, 300, 200))
    s = read_sweep(p, calibration=xml)
    c = read_calibration(xml)
    assert s.poses is None and s.spacing == pytest.approx(c.spacing) and not s.meta["spacing_placeholder"]
    np.testing.assert_allclose(s.image_affine, c.image_affine)
    assert "calibration gives the pixel spacing only" in s.meta["note"]


def test_non_rigid_image_to_reference_per_frame(tmp_path):
    """What PLUS writes when it records with a calibration: ImageToReference = chain @ fCal matrix."""
    cal = sheared_calibration()
    mats = [rigid(k) @ cal for k in range(T)]
    ff = [{"ImageToReferenceTransform": mat_str(m), "ImageToReferenceTransformStatus": "OK"} for m in mats]
    s = read_sweep(make_mha(tmp_path / "n.igs.mha", frames_uint8(T), ff))
    c = read_calibration(device_set_xml(tmp_path / "x.xml", cal))
    assert s.spacing == pytest.approx(c.spacing)
    np.testing.assert_allclose(s.image_affine, c.image_affine, atol=1e-9)
    np.testing.assert_allclose(s.poses, np.stack([rigid(k) for k in range(T)]) @ c.rigid, atol=1e-9)
    np.testing.assert_allclose(s.pixel_to_world()[..., [0, 1, 3]], np.stack(mats)[..., [0, 1, 3]], atol=1e-9)
    m2 = mats[2].copy()  # frame 2's columns at another angle (3 % more shear), their lengths kept
    c0, c1 = m2[:3, 0], m2[:3, 1]
    tilted = c1 + 0.03 * np.linalg.norm(c1) * c0 / np.linalg.norm(c0)
    m2[:3, 1] = tilted * np.linalg.norm(c1) / np.linalg.norm(tilted)
    ff[2]["ImageToReferenceTransform"] = mat_str(m2)
    with pytest.raises(SweepError, match="Seq_Frame0002_ImageToReferenceTransform is not rigid like the other frames"):
        read_sweep(make_mha(tmp_path / "m.igs.mha", frames_uint8(T), ff))


@pytest.mark.parametrize("es, rows, marked", [("1 1 1", 300, True), ("0.2 0.2 1", 6, True), ("0.1 0.1 1", 300, False),
                                              ("2 2 1", 300, True)])
def test_placeholder_spacing(tmp_path, es, rows, marked):
    fr = frames_uint8(3, rows, 5)
    p = make_mha(tmp_path / "e.mha", fr)
    p.write_bytes(p.read_bytes().replace(b"ElementSpacing = 1 1 1", f"ElementSpacing = {es}".encode()))
    s = read_sweep(p)
    assert s.meta["spacing_placeholder"] is marked and s.meta["spacing_source"] == "ElementSpacing"
    if marked:
        with pytest.raises(SweepError, match="--pixel-spacing SX SY .* or --calibration FILE"):
            require_metric_spacing(s)
    given = read_sweep(p, spacing=(1.0, 1.0))  # the user's word is taken, even for 1 mm
    assert not given.meta["spacing_placeholder"] and require_metric_spacing(given) is given


def test_pixel_scaled_image_to_reference_is_not_a_placeholder(tmp_path):
    p = make_mha(tmp_path / "a.igs.mha", frames_uint8(3, 300, 5), plus_fields([rigid(k) for k in range(3)], (1, 1)))
    s = read_sweep(p)
    assert s.spacing == (1.0, 1.0) and not s.meta["spacing_placeholder"]  # the scale is the transform's


def test_calibration_for_other_formats(tmp_path, files):
    _, cal, xml, _ = files
    cv2 = pytest.importorskip("cv2")
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, f in enumerate(frames_uint8(3, 30, 20)):
        cv2.imwrite(str(folder / f"f{k}.png"), f)
    s = read_sweep(folder, calibration=xml)
    assert s.spacing == pytest.approx(read_calibration(xml).spacing) and s.image_affine is not None
    sl = make_nrrd(tmp_path / "s.seq.nrrd", np.zeros((5, 6, 1, 2), np.uint8), kinds="domain domain domain list",
                   directions="(0.3,0,0) (0,0.2,0) (0,0,1) none")
    with pytest.raises(SweepError, match="does not apply to a Slicer .seq.nrrd"):
        read_sweep(sl, calibration=xml)
    with pytest.raises(SweepError, match="reference= names a PLUS coordinate frame"):
        read_sweep(folder, spacing=(1, 1), reference="Tracker")
