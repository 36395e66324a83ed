"""The PLUS transform chain (Image -> Probe -> Tracker -> Reference), statuses, world frames, spacing."""
from __future__ import annotations

import numpy as np
import pytest

from dc2core.errors import FileFormatError, SweepError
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


def test_a_transform_in_the_device_set_and_per_frame_is_the_frame_s_as_in_plus(files):
    """vtkIGSIOTransformRepository::SetTransform updates an existing transform with each frame's
    value and refuses its inverse: the file's ImageToProbe wins over the device set's, its
    ProbeToImage is left out. A single-matrix calibration has no PLUS counterpart and wins."""
    d, cal, xml, _ = files
    per_frame = rigid(1) @ np.diag([0.5, 0.5, 1, 1])
    other = {k: {"ImageToProbeTransform": mat_str(per_frame)} for k in range(T)}
    p = make_mha(d / "c.igs.mha", frames_uint8(T), _fields(extra=other))
    s = read_sweep(p, calibration=xml)
    assert s.spacing == pytest.approx((0.5, 0.5)) and s.meta["spacing_source"] == "ImageToProbeTransform scale"
    assert "the file's per-frame ImageToProbeTransform replaces the device set's ImageToProbe" in s.meta["note"]
    assert s.meta["pose_source"] == "ImageToProbe + ProbeToTracker + inv(ReferenceToTracker)"
    np.testing.assert_allclose(s.pixel_to_world(), np.stack([rigid(k) for k in range(T)]) @ per_frame, atol=1e-9)
    assert read_sweep(p).spacing == pytest.approx((0.5, 0.5))  # without a calibration the file's is used too
    txt = d / "cal.txt"
    txt.write_text("\n".join(" ".join(repr(float(v)) for v in r) for r in cal) + "\n")
    m = read_sweep(p, calibration=txt)  # a matrix the caller gives is not a device set: it wins
    assert m.spacing == pytest.approx(read_calibration(xml).spacing)
    assert "the file's ImageToProbeTransform is ignored: the calibration gives ImageToProbe" in m.meta["note"]
    inverse = {k: {"ProbeToImageTransform": mat_str(np.linalg.inv(per_frame))} for k in range(T)}
    q = read_sweep(make_mha(d / "i.igs.mha", frames_uint8(T), _fields(extra=inverse)), calibration=xml)
    assert q.spacing == pytest.approx(read_calibration(xml).spacing)
    assert ("the file's ProbeToImageTransform is left out: the device set gives its inverse ImageToProbe"
            in q.meta["note"])


#: TransducerToProbe of PlusLibData ConfigFiles/PlusDeviceSet_Server_Ultrasonix_C5-2_Ascension3DG_calibrated.xml
#: ("calibrated for any imaging depth"): 6 % shorter second column, as Ultrasonix's calibration gives it.
C5_2_TRANSDUCER_TO_PROBE = np.array([[0.0034, 0.9433, -0.0140, -29.7558], [-1.0000, 0.0033, 0.0087, -0.0870],
                                     [0.0087, 0.0132, 0.9999, -0.7053], [0, 0, 0, 1.0]])


def _image_to_transducer(spacing, origin_px):
    """What vtkPlusUsDevice::CalculateImageToTransducer writes: pixel scale, transducer origin at 0."""
    m = np.diag([spacing[0], spacing[1], spacing[0], 1.0])
    m[:2, 3] = -np.asarray(origin_px) * np.asarray(spacing)
    return m


def test_device_set_with_transducer_to_probe_only_and_a_per_frame_image_to_transducer(tmp_path):
    """PLUS's any-depth layout: the device set holds TransducerToProbe, the recording a per-frame
    ImageToTransducerTransform; PLUS's repository chains them; so does DC2 (issue F4)."""
    i2t = _image_to_transducer((0.3, 0.25), (80.0, -12.0))
    xml = device_set_xml(tmp_path / "devset.xml", None, others=[("Transducer", "Probe", C5_2_TRANSDUCER_TO_PROBE)])
    extra = {k: {"ImageToTransducerTransform": mat_str(i2t), "ImageToTransducerTransformStatus": "OK"}
             for k in range(T)}
    p = make_mha(tmp_path / "t.igs.mha", frames_uint8(T, 40, 30), _fields(extra=extra))
    s = read_sweep(p, calibration=xml)
    plus = np.stack([np.linalg.inv(REF) @ REF @ rigid(k) @ C5_2_TRANSDUCER_TO_PROBE @ i2t for k in range(T)])
    np.testing.assert_allclose(s.pixel_to_world()[..., [0, 1, 3]], plus[..., [0, 1, 3]], atol=1e-9)
    assert s.meta["pose_source"] == "ImageToTransducer + TransducerToProbe[calibration] + ProbeToTracker + " \
                                    "inv(ReferenceToTracker)"
    assert s.meta["world"] == "Reference" and s.meta["spacing_source"] == "ImageToTransducerTransform scale"
    assert s.image_affine is not None  # the 6 % of the Ultrasonix matrix, as PLUS applies it
    assert s.meta["calibration"]["transforms"] == ["TransducerToProbe"]
    tr = read_sweep(p, calibration=xml, reference="Tracker")
    np.testing.assert_allclose(tr.pixel_to_world()[..., [0, 1, 3]], (REF @ plus)[..., [0, 1, 3]], atol=1e-9)
    # the device set may hold the link in the other direction (used inverted, as PLUS does)
    inv = device_set_xml(tmp_path / "inv.xml", None,
                         others=[("Probe", "Transducer", np.linalg.inv(C5_2_TRANSDUCER_TO_PROBE))])
    np.testing.assert_allclose(read_sweep(p, calibration=inv).pixel_to_world(), s.pixel_to_world(), atol=1e-9)
    # one with ImageToTransducer too links Image to Probe by itself: an ordinary calibration
    both = device_set_xml(tmp_path / "both.xml", None, others=[("Image", "Transducer", i2t),
                                                                ("Transducer", "Probe", C5_2_TRANSDUCER_TO_PROBE)])
    c = read_calibration(both)
    np.testing.assert_allclose(c.pixel_to_probe, C5_2_TRANSDUCER_TO_PROBE @ i2t, atol=1e-12)
    plain = make_mha(tmp_path / "p.igs.mha", frames_uint8(T, 40, 30), _fields())
    b = read_sweep(plain, calibration=both)
    assert b.meta["pose_source"] == ("ImageToTransducer[calibration] + TransducerToProbe[calibration] + "
                                     "ProbeToTracker + inv(ReferenceToTracker)")
    np.testing.assert_allclose(b.pixel_to_world(), s.pixel_to_world(), atol=1e-9)


def test_a_device_set_that_cannot_be_linked_names_the_files_and_frames(tmp_path):
    xml = device_set_xml(tmp_path / "devset.xml", None, others=[("Transducer", "Probe", C5_2_TRANSDUCER_TO_PROBE)])
    p = make_mha(tmp_path / "n.igs.mha", frames_uint8(T, 40, 30), _fields())  # no ImageToTransducer
    with pytest.raises(SweepError) as info:
        read_sweep(p, calibration=xml)
    msg = str(info.value)
    assert msg.startswith(str(p)) and "devset.xml does not link Image to Probe" in msg
    assert "Image is in no transform" in msg and "ImageToTransducerTransform" in msg
    with pytest.raises(SweepError, match="ImageToTransducerTransform.*device set gives no pixel spacing either"):
        read_sweep(p, calibration=xml, tracking="optional")  # untracked, it would still need the spacing
    with pytest.raises(SweepError, match="tracking='ignore' reads none of the file's transforms"):
        read_sweep(p, calibration=xml, tracking="ignore")
    with pytest.raises(SweepError, match="devset.xml does not link Image to Probe"):  # a file without transforms
        read_sweep(make_mha(tmp_path / "u.igs.mha", frames_uint8(T, 40, 30)), calibration=xml)
    with pytest.raises(FileFormatError) as info:  # alone, it is no Image -> Probe calibration
        read_calibration(xml)
    msg = str(info.value)
    assert msg.startswith(str(xml)) and "no ImageToProbe transform (or its inverse) in CoordinateDefinitions; " \
        "found TransducerToProbe; no chain of them links Image to Probe (Image is in no transform; Probe is linked " \
        "to Transducer)" in msg
    far = device_set_xml(tmp_path / "far.xml", None, others=[("Image", "Transducer", np.eye(4)),
                                                             ("Probe", "Tracker", np.eye(4))])
    with pytest.raises(FileFormatError, match="Image is linked to Transducer; Probe is linked to Tracker"):
        read_calibration(far)
    wrong = {k: {"ImageToTransducerTransform": mat_str(np.diag([0.3, 0.25, 0.3, 1]))} for k in range(T)}
    with pytest.raises(SweepError, match="chain from Image to Stage .*Stage is in no transform.*devset.xml"):
        read_sweep(make_mha(tmp_path / "w.igs.mha", frames_uint8(T, 40, 30), _fields(extra=wrong)), calibration=xml,
                   reference="Stage")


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
    # an untracked Slicer sequence with the 1 mm geometry of a PLUS image: the calibration gives the spacing
    sl = make_nrrd(tmp_path / "s.seq.nrrd", np.zeros((5, 6, 1, 2), np.uint8), kinds="domain domain domain list",
                   directions="(1,0,0) (0,1,0) (0,0,1) none")
    s = read_sweep(sl, calibration=xml)
    assert s.spacing == pytest.approx(read_calibration(xml).spacing) and s.meta["spacing_source"] == "calibration"
    assert s.poses is None and s.image_affine is not None and not s.meta["spacing_placeholder"]
    sl = make_nrrd(tmp_path / "s.seq.nrrd", np.zeros((5, 6, 1, 2), np.uint8), kinds="domain domain domain list",
                   directions="(0.3,0,0) (0,0.2,0) (0,0,1) none")
    with pytest.raises(SweepError, match="the image geometry already does") as e:  # pixels scaled twice
        read_sweep(sl, calibration=xml)
    assert "s.seq.nrrd" in str(e.value)
    with pytest.raises(SweepError, match="reference= names a PLUS coordinate frame"):
        read_sweep(folder, spacing=(1, 1), reference="Tracker")
