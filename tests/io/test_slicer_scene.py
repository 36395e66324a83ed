"""Slicer recordings as a SlicerIGT user saves them: the image sequence under a fixed ImageToProbe
calibration (a separate transform file) with only ProbeToReference recorded, Slicer's own default
file names, and the 1 x 1 mm geometry of images received from PLUS over OpenIGTLink.

Every file is written here in the layout Slicer writes: the image sequence as
vtkITKImageSequenceWriter saves a scalar volume sequence (list axis last, gzip, ``axis 3 index
values``), the transform sequence as vtkMRMLLinearTransformSequenceStorageNode writes it (header
only, ``DimSize = 0 0 N``, the node's matrix to parent in RAS, no final newline), the calibration as
Slicer saves a linear transform node (ITK, LPS, from parent: ``inv(F M F)``, via SimpleITK).
"""
from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.batch import list_cases
from dc2core.cli import main
from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep, require_metric_spacing
from mhafactory import frames_uint8, make_mha, plus_fields, rigid

F = np.diag([-1.0, -1.0, 1.0, 1.0])  # RAS <-> LPS
SP = (0.3, 0.25)  # the real pixel size, known only to the calibration (or a pixel-scaled ImageToReference)
T, H, W = 8, 80, 64  # 20 mm deep at 0.25 mm: a plausible frame


def _probe_to_reference(k: int) -> np.ndarray:
    """A freehand-like probe pose (RAS, mm): a slow tilt and a slide."""
    a = 0.03 * k
    m = np.eye(4)
    m[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    m[:3, 3] = [5.0 + 0.2 * k, -3.0 + 0.1 * k, 40.0 + 0.8 * k]
    return m


CAL_RIGID = rigid(3)  # image frame (mm) -> probe: rotated and offset, as an fCal result is
CAL = CAL_RIGID @ np.diag([SP[0], SP[1], 1.0, 1.0])  # ImageToProbe as PLUS / Slicer hold it: pixels -> probe mm
PROBE = [_probe_to_reference(k) for k in range(T)]
#: frame_to_world (LPS) of the truth: pixel (i, j) is at F @ ProbeToReference @ ImageToProbe @ (i, j, 0, 1)
TRUTH = np.stack([F @ p @ CAL_RIGID for p in PROBE])


def _frames(t=T, h=H, w=W):
    return frames_uint8(t, h, w, seed=4)


def _image_sequence(path, frames, *, directions="(-1,0,0) (0,-1,0) (0,0,1)", origin="(0,0,0)"):
    """A scalar volume sequence as Slicer saves it. The default geometry is the 1 mm identity
    IJK-to-RAS of an image from PLUS over OpenIGTLink (LPS directions -1 -1 1)."""
    t, h, w = frames.shape
    hdr = ("NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\n"
           f"type: unsigned char\ndimension: 4\nspace: left-posterior-superior\nsizes: {w} {h} 1 {t}\n"
           f"space directions: {directions} none\nkinds: domain domain domain list\n"
           'labels: "" "" "" "time"\nunits: "" "" "" "s"\nendian: little\nencoding: gzip\n'
           f"space origin: {origin}\nDataNodeClassName:=vtkMRMLScalarVolumeNode\naxis 3 index type:=numeric\n"
           "axis 3 index values:=" + " ".join(f"{0.05 * k:g}" for k in range(t)) + "\n\n")
    path.write_bytes(hdr.encode() + gzip.compress(np.ascontiguousarray(frames).tobytes()))
    return path


def _transform_sequence(path, name, mats, times=None, status=None):
    """A linear transform sequence as vtkMRMLLinearTransformSequenceStorageNode writes it (index
    values ``times``, default 0.05 s apart as the image sequence's; ``status``: {item: status})."""
    times = [0.05 * k for k in range(len(mats))] if times is None else times
    lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
             "CompressedData = False", f"DimSize = 0 0 {len(mats)}", "ElementSpacing = 1 1 1", "Offset = 0 0 0",
             "TransformMatrix = 1 0 0 0 1 0 0 0 1", "ElementType = MET_UCHAR", "Kinds = domain domain list"]
    for k, m in enumerate(mats):
        lines += [f"Seq_Frame{k:04d}_{name}Transform =" + " ".join(f"{v:.12g}" for v in np.ravel(m)),
                  f"Seq_Frame{k:04d}_{name}TransformStatus = {(status or {}).get(k, 'OK')}",
                  f"Seq_Frame{k:04d}_Timestamp = {times[k]:.6g}"]
    lines.append("ElementDataFile = LOCAL")
    path.write_text("\n".join(lines))
    return path


def _slicer_transform_file(path, to_parent):
    """A linear transform node saved by Slicer (.h5): ITK's from-parent transform in LPS, inv(F M F)."""
    itk = np.linalg.inv(F @ to_parent @ F)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(itk[:3, :3].ravel().tolist())
    tx.SetTranslation(itk[:3, 3].tolist())
    sitk.WriteTransform(tx, str(path))
    return path


def _cli(args, capsys):
    """(exit status, stderr lines) of `dc2 ARGS` run in process."""
    rc = main([str(a) for a in args] + ["--progress-format", "none"])
    return rc, capsys.readouterr().err.strip().splitlines()


def _refused(rc, err, out, *words):
    assert rc == 2 and not out.exists()
    assert len(err) == 1 and err[0].startswith("dc2: error: "), err
    assert all(w in err[0] for w in words), err[0]


# ---------------------------------------------------------------------------------------------
# F1: the image under a fixed ImageToProbe calibration, only ProbeToReference recorded
# ---------------------------------------------------------------------------------------------

@pytest.fixture
def probe_recording(tmp_path):
    """Image_Image (1 mm geometry) under ImageToProbe (saved as .h5) under ProbeToReference (recorded)."""
    img = _image_sequence(tmp_path / "rec.seq.nrrd", _frames())
    _transform_sequence(tmp_path / "rec_transforms.seq.mha", "ProbeToReference-Sequence", PROBE)
    cal = _slicer_transform_file(tmp_path / "ImageToProbe.h5", CAL)
    return img, cal


def test_probe_to_reference_without_calibration_is_refused_naming_the_file(probe_recording):
    img, _ = probe_recording
    with pytest.raises(SweepError, match="pass --calibration FILE") as e:
        read_sweep(img, masks=None)
    msg = str(e.value)
    assert msg.startswith(f"{img}: ") and "rec_transforms.seq.mha" in msg and "ProbeToReference" in msg
    assert "1 x 1 mm" in msg
    # read untracked where tracking is optional (sensorless reconstruction), saying why
    s = read_sweep(img, masks=None, tracking="optional")
    assert s.poses is None and "--calibration" in s.meta["tracking_unusable"]
    assert s.meta["spacing_placeholder"]  # and the 1 mm pixels are not taken as real


def test_calibration_places_the_frames_as_the_slicer_scene_does(probe_recording, tmp_path):
    img, cal = probe_recording
    s = read_sweep(img, masks=None, calibration=cal)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    assert s.spacing == pytest.approx(SP, rel=1e-9) and s.image_affine is None
    assert s.meta["spacing_source"] == "calibration" and not s.meta["spacing_placeholder"]
    assert s.meta["pose_source"] == "ImageToProbe[calibration] + ProbeToReference-Sequence"
    assert s.meta["calibration"]["source"] == str(cal) and s.meta["world"] == "LPS"
    np.testing.assert_allclose(s.timestamps, 0.05 * np.arange(T))
    # the same recording with the calibration folded in (PLUS's ImageToReference): the same sweep
    other = _image_sequence(tmp_path / "plus.seq.nrrd", _frames())
    _transform_sequence(tmp_path / "plus_transforms.seq.mha", "ImageToReference", [p @ CAL for p in PROBE])
    ref = read_sweep(other, masks=None)
    np.testing.assert_allclose(s.poses, ref.poses, atol=1e-6)
    assert ref.spacing == pytest.approx(s.spacing)
    # the calibration as a 4x4 text matrix (PLUS convention) gives the same
    txt = tmp_path / "ImageToProbe.txt"
    txt.write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in CAL) + "\n")
    np.testing.assert_allclose(read_sweep(img, masks=None, calibration=txt).poses, TRUTH, atol=1e-6)


def test_calibration_is_refused_where_the_transform_already_maps_the_image(tmp_path):
    img = _image_sequence(tmp_path / "plus.seq.nrrd", _frames())
    _transform_sequence(tmp_path / "plus_transforms.seq.mha", "ImageToReference-Sequence", [p @ CAL for p in PROBE])
    cal = _slicer_transform_file(tmp_path / "ImageToProbe.h5", CAL)
    with pytest.raises(SweepError, match="already maps the image") as e:
        read_sweep(img, masks=None, calibration=cal)
    assert str(e.value).startswith(f"{img}: ")
    # a pixel-scaled calibration on an image that already has real pixel sizes would scale them twice
    real = _image_sequence(tmp_path / "real.seq.nrrd", _frames(), directions="(-0.3,0,0) (0,-0.25,0) (0,0,1)")
    with pytest.raises(SweepError, match="the image geometry already does"):
        read_sweep(real, masks=None, calibration=cal)


def test_probe_to_reference_over_real_image_geometry_still_reads(tmp_path):
    """The image volume's own geometry (real spacing and origin) places it in the probe frame: read
    as before, with a note."""
    geo = np.eye(4)  # IJK -> RAS of the image: the calibration, in the volume's geometry
    geo[:3, :3] = CAL[:3, :3]
    geo[:3, 3] = CAL[:3, 3]
    lps = F @ geo
    dirs = " ".join("(" + ",".join(repr(float(v)) for v in lps[:3, k]) + ")" for k in range(3))
    img = _image_sequence(tmp_path / "geo.seq.nrrd", _frames(), directions=dirs,
                          origin="(" + ",".join(repr(float(v)) for v in lps[:3, 3]) + ")")
    _transform_sequence(tmp_path / "geo_transforms.seq.mha", "ProbeToReference", PROBE)
    s = read_sweep(img, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    assert s.spacing == pytest.approx(SP) and s.meta["spacing_source"] == "space directions"
    assert "taken as the image's parent transform" in s.meta["note"]


def test_cli_compound_with_and_without_the_calibration(probe_recording, tmp_path, capsys):
    img, cal = probe_recording
    out = tmp_path / "out"
    rc, err = _cli(["compound", img, "--out", out, "--no-segmentation", "--voxel-size", "1"], capsys)
    _refused(rc, err, out, str(img), "--calibration", "ProbeToReference")
    rc, err = _cli(["compound", img, "--calibration", cal, "--out", out, "--no-segmentation", "--voxel-size", "1"],
                   capsys)
    assert rc == 0, err
    r = json.loads((out / "report.json").read_text())
    assert r["pixel_spacing_mm"] == pytest.approx(SP) and r["pose_source"].startswith("ImageToProbe[calibration]")
    assert r["input_format"] == "slicer-seq-nrrd" and r["pixel_spacing_source"] == "calibration"
    assert r["calibration"]["transform"] == "ImageToProbe"


# ---------------------------------------------------------------------------------------------
# F2: Slicer's default file names, --transforms
# ---------------------------------------------------------------------------------------------

def _slicer_named(folder, *extra):
    """A recording saved by Slicer under its default names (node name + extension)."""
    folder.mkdir()
    img = _image_sequence(folder / "Image_Reference-Sequence.seq.nrrd", _frames())
    tp = _transform_sequence(folder / "ImageToReference-Sequence.seq.mha", "ImageToReference-Sequence",
                             [p @ CAL for p in PROBE])
    for name in extra:
        _transform_sequence(folder / f"{name}-Sequence.seq.mha", f"{name}-Sequence", PROBE)
    return img, tp


def test_the_folders_only_transform_sequence_is_paired_and_said_so(tmp_path, capsys):
    img, tp = _slicer_named(tmp_path / "scene")
    s = read_sweep(img, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    assert s.meta["transforms"] == str(tp) and s.spacing == pytest.approx(SP)
    (warning,) = s.meta["read_warnings"]
    assert "ImageToReference-Sequence.seq.mha paired with Image_Reference-Sequence.seq.nrrd by guess" in warning
    assert "Image_Reference-Sequence_transforms.seq.mha" in warning and warning in s.meta["note"]
    out = tmp_path / "out"
    rc, err = _cli(["compound", img, "--out", out, "--no-segmentation", "--voxel-size", "1"], capsys)
    assert rc == 0 and any("by guess" in line for line in err), err
    assert any("by guess" in w for w in json.loads((out / "report.json").read_text())["warnings"])


def test_several_candidates_are_listed_not_guessed(tmp_path, capsys):
    img, tp = _slicer_named(tmp_path / "scene", "StylusToReference")
    s = read_sweep(img, masks=None)
    assert s.poses is None and s.meta["spacing_placeholder"]
    missing = s.meta["transforms_missing"]
    assert "no transform sequence Image_Reference-Sequence_transforms.seq.mha beside it" in missing
    assert "ImageToReference-Sequence.seq.mha, StylusToReference-Sequence.seq.mha" in missing
    assert "--transforms FILE" in missing
    with pytest.raises(SweepError, match="evaluation needs tracked poses.*Image_Reference-Sequence_transforms"):
        s.require_poses(why="evaluation")  # dc2 evaluate / calibrate / train say it too
    out = tmp_path / "out"
    rc, err = _cli(["compound", img, "--out", out, "--no-segmentation", "--voxel-size", "1"], capsys)
    _refused(rc, err, out, str(img), "Image_Reference-Sequence_transforms.seq.mha",
             "ImageToReference-Sequence.seq.mha", "StylusToReference-Sequence.seq.mha", "--transforms")
    rc, err = _cli(["compound", img, "--transforms", tp, "--out", out, "--no-segmentation", "--voxel-size", "1"],
                   capsys)
    assert rc == 0, err
    r = json.loads((out / "report.json").read_text())
    assert r["pose_source"] == "ImageToReference-Sequence" and r["pixel_spacing_mm"] == pytest.approx(SP)
    assert not any("by guess" in w for w in r["warnings"])
    # the untracked read names the candidates in compound's error too (with a real pixel size)
    real = _image_sequence(tmp_path / "scene" / "Real.seq.nrrd", _frames(), directions="(-0.3,0,0) (0,-0.25,0) (0,0,1)")
    out2 = tmp_path / "out2"
    rc, err = _cli(["compound", real, "--out", out2, "--no-segmentation"], capsys)
    _refused(rc, err, out2, "has no tracking", "Real_transforms.seq.mha", "StylusToReference-Sequence.seq.mha")


def test_a_lone_candidate_on_another_clock_is_not_paired(tmp_path):
    folder = tmp_path / "scene"
    folder.mkdir()
    img = _image_sequence(folder / "Image_Reference-Sequence.seq.nrrd", _frames())
    _transform_sequence(folder / "ProbeToReference-Sequence.seq.mha", "ProbeToReference-Sequence", PROBE[:-1],
                        times=[60 + 0.05 * k for k in range(T - 1)])
    s = read_sweep(img, masks=None)
    assert s.poses is None
    assert (f"the only candidate in its folder, ProbeToReference-Sequence.seq.mha, is not paired (it has {T - 1} "
            f"items, the image sequence {T}, and its index values (60-60.3 s) do not cover the images' (0-0.35 s))"
            ) in s.meta["transforms_missing"]
    assert "--transforms FILE" in s.meta["transforms_missing"] and s.meta["read_warnings"]
    # another recording's sibling (X_transforms.seq.mha beside X.seq.nrrd) is not a candidate
    _image_sequence(folder / "X.seq.nrrd", _frames())
    _transform_sequence(folder / "X_transforms.seq.mha", "ImageToReference", [p @ CAL for p in PROBE])
    assert "X_transforms" not in read_sweep(img, masks=None).meta["transforms_missing"]


# ---------------------------------------------------------------------------------------------
# F3: a tracker recorded at its own rate: images and transforms paired by index value (time)
# ---------------------------------------------------------------------------------------------

def _probe_at(t: float) -> np.ndarray:
    """The probe pose of :func:`_probe_to_reference` at time t (s), the images being 0.05 s apart:
    a constant-rate tilt about one axis and a straight slide. SLERP gives the recorded
    ImageToReference's rotation exactly between two samples; its position (the calibration's offset
    turned by the tilt) follows an arc, which the linear interpolation misses by under 2 um here."""
    return _probe_to_reference(t / 0.05)


def _tracker(folder, times, status=None, name="ImageToReference-Sequence", offset=0.0):
    """Images at 0.05 s steps from 0, transforms recorded at ``times`` (the pose at ``times - offset``:
    ``offset`` is a tracker clock's)."""
    folder.mkdir(exist_ok=True)
    img = _image_sequence(folder / "Image_Reference-Sequence.seq.nrrd", _frames())
    tp = _transform_sequence(folder / f"{name}.seq.mha", name, [_probe_at(x - offset) @ CAL for x in times],
                             times=times, status=status)
    return img, tp


def test_a_faster_tracker_is_paired_by_time_not_by_item(tmp_path):
    """Slicer records each sequence when its node changes: a 60 Hz tracker under 20 Hz images gives
    three times the items. Each image takes the transform at its own index value."""
    times = [k / 60 for k in range(3 * T)]
    img, tp = _tracker(tmp_path / "scene", times)
    s = read_sweep(img, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    assert s.spacing == pytest.approx(SP) and s.n_frames == T
    np.testing.assert_allclose(s.timestamps, 0.05 * np.arange(T))
    guess, paired = s.meta["read_warnings"]
    assert "by guess" in guess and "recorded over the same time" in guess
    assert f"paired by index value (time)" in paired and f"{T} images, {3 * T} transforms" in paired
    assert f"{T} frames at a transform's own time, 0 interpolated" in paired


def test_a_slower_tracker_is_interpolated_as_plus_interpolates(tmp_path):
    """Transforms at 13 Hz, off the images' times: SLERP and linear interpolation between the two
    nearest give the pose at each image's time (exact for this constant-rate motion); an image after
    the last transform has no pose and is left out, as a frame with invalid tracking is."""
    times = [k / 13 for k in range(5)]  # 0 .. 0.31 s: the last image (0.35 s) is after the last one
    img, tp = _tracker(tmp_path / "scene", times)
    s = read_sweep(img, masks=None)
    assert s.n_frames == T - 1 and s.meta["dropped_frames"] == [T - 1]
    np.testing.assert_allclose(s.poses, TRUTH[:-1], atol=2e-3)
    np.testing.assert_allclose(s.timestamps, 0.05 * np.arange(T - 1))
    paired = next(w for w in s.meta["read_warnings"] if "paired by index value" in w)
    assert "1 frame at a transform's own time" in paired and f"{T - 2} interpolated" in paired
    assert "1 frame outside the transforms' time span has no pose" in paired
    # the previous transform, as Slicer's browser shows it, would be up to a tracker period late
    lag = np.linalg.norm(_probe_at(times[1])[:3, 3] - _probe_at(0.1)[:3, 3])
    assert lag > 0.1  # mm: what interpolation saves here


def test_a_non_finite_transform_is_refused_before_it_is_interpolated(tmp_path):
    """NumPy's SVD of an infinite matrix does not return: a transform holding inf (or NaN) with
    status OK is refused, naming it, before any pairing by time."""
    from dc2core.errors import SweepError

    times = [k / 13 for k in range(6)]
    img, tp = _tracker(tmp_path / "scene", times)
    import re

    text = tp.read_bytes()  # the first number of one transform replaced by inf
    tp.write_bytes(re.sub(rb"(Seq_Frame0002_[^ =]*Transform =\s*)\S+", rb"\g<1>inf", text, count=1))
    with pytest.raises(SweepError, match="Seq_Frame0002_ImageToReference-SequenceTransform contains NaN or infinity"):
        read_sweep(img, masks=None)


def test_a_mirrored_calibration_with_square_pixels_is_interpolated_as_it_is(tmp_path):
    """ImageToReference whose third column is -(x cross y) (a mirrored calibration, as the reader
    accepts it) with square pixels: the interpolated pose keeps the pixel scale and the plane (the
    reflection is not moved onto an in-plane axis between two transforms)."""
    folder = tmp_path / "scene"
    folder.mkdir()
    mirrored = CAL_RIGID @ np.diag([0.25, 0.25, -1.0, 1.0])
    times = [k / 13 for k in range(6)]  # 0 .. 0.38 s: every image between two transforms
    img = _image_sequence(folder / "Image_Reference-Sequence.seq.nrrd", _frames())
    _transform_sequence(folder / "ImageToReference-Sequence.seq.mha", "ImageToReference-Sequence",
                        [_probe_at(x) @ mirrored for x in times], times=times)
    s = read_sweep(img, masks=None)
    assert s.n_frames == T and s.spacing == pytest.approx((0.25, 0.25))
    np.testing.assert_allclose(s.poses, TRUTH, atol=2e-3)


def test_a_gap_or_an_invalid_transform_leaves_the_frames_between_without_a_pose(tmp_path):
    times = [0.0, 0.02, 0.07, 0.12, 0.13, 0.7]  # 0.13 -> 0.7 s: more than 0.5 s without tracking
    img, tp = _tracker(tmp_path / "scene", times, status={2: "INVALID"})
    s = read_sweep(img, masks=None)
    # images at 0.05 and 0.10 s sit next to the INVALID item (0.07 s); 0.15-0.35 s fall in the gap
    assert s.meta["dropped_frames"] == [1, 2, 3, 4, 5, 6, 7] and s.n_frames == 1
    k = read_sweep(img, masks=None, invalid_tracking="keep")
    assert k.meta["tracked_frames"] == [0]
    paired = next(w for w in k.meta["read_warnings"] if "paired by index value" in w)
    assert "5 frames between transforms more than 0.5 s apart" in paired
    assert "2 frames next to an invalid transform" in paired


def test_as_many_items_on_shifted_times_pair_by_time_and_on_another_clock_by_item(tmp_path):
    shifted = [0.05 * k + 0.02 for k in range(T)]  # same count, recorded 20 ms after each image
    img, tp = _tracker(tmp_path / "a", shifted)
    s = read_sweep(img, masks=None)
    assert s.meta["dropped_frames"] == [0]  # the first image is before the first transform
    np.testing.assert_allclose(s.poses, TRUTH[1:], atol=1e-3)
    clock = [1000 + 0.05 * k for k in range(T)]  # the same items on a tracker's own clock
    img, tp = _tracker(tmp_path / "b", clock, offset=1000)
    s = read_sweep(img, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    assert not any("paired by index value" in w for w in s.meta["read_warnings"])
    assert not any("item by item" in w for w in s.meta["read_warnings"])


def test_as_many_items_overlapping_less_than_half_pair_by_item_and_say_so(tmp_path):
    """As many items whose index values overlap the images' by less than half their span (0.25-0.6 s
    against 0-0.35 s: a tracker clock's offset, or one clock and a late tracker): item k is frame k,
    as before, but not silently: had both been on one clock, frame 0 would have taken the 0.25 s pose."""
    late = [0.25 + 0.05 * k for k in range(T)]
    img, tp = _tracker(tmp_path / "c", late, offset=0.25)
    s = read_sweep(img, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    item = [w for w in s.meta["read_warnings"] if "item by item" in w]
    assert len(item) == 1 and item[0].startswith("ImageToReference-Sequence.seq.mha: paired item by item")
    assert "(0.25-0.6 s) differ from the images' (0-0.35 s)" in item[0] and item[0] in s.meta["note"]
    assert not any("paired by index value" in w for w in s.meta["read_warnings"])


def test_pose_interpolation_keeps_a_pixel_scale_and_takes_the_short_arc():
    from scipy.spatial.transform import Rotation

    from dc2core.io.timing import interpolate_matrix

    a, b = np.eye(4), np.eye(4)
    a[:3, :3] = Rotation.from_euler("z", 170, degrees=True).as_matrix() @ np.diag([0.3, 0.25, 1.0])
    b[:3, :3] = Rotation.from_euler("z", -170, degrees=True).as_matrix() @ np.diag([0.3, 0.25, 1.0])
    a[:3, 3], b[:3, 3] = [0, 0, 0], [10, 20, 30]
    m = interpolate_matrix(a, b, 0.5)
    np.testing.assert_allclose(m[:3, :3], Rotation.from_euler("z", 180, degrees=True).as_matrix()
                               @ np.diag([0.3, 0.25, 1.0]), atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [5, 10, 15])
    np.testing.assert_allclose(interpolate_matrix(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_matrix(a, b, 1.0), b, atol=1e-12)


def test_transforms_option_bad_inputs(tmp_path, capsys):
    img, _ = _slicer_named(tmp_path / "scene")
    out = tmp_path / "out"
    missing = tmp_path / "nothere.seq.mha"
    rc, err = _cli(["compound", img, "--transforms", missing, "--out", out, "--no-segmentation"], capsys)
    _refused(rc, err, out, str(missing), "transform sequence not found")
    short = _transform_sequence(tmp_path / "short.seq.mha", "ImageToReference", PROBE[:3],
                                times=[100 + 0.05 * k for k in range(3)])  # another clock: nothing to pair
    rc, err = _cli(["reconstruct", img, "--transforms", short, "--out", out, "--no-segmentation"], capsys)
    assert rc == 2 and not out.exists()  # the user named it: it must pair with the images, even sensorless
    assert "short.seq.mha" in err[-1] and "do not overlap the image sequence's" in err[-1], err
    plus = make_mha(tmp_path / "p.igs.mha", _frames(), plus_fields([rigid(k) for k in range(T)], SP))
    with pytest.raises(SweepError, match="transforms= names the transform sequence of a Slicer .seq.nrrd"):
        read_sweep(plus, masks=None, transforms=short)
    with pytest.raises(FileFormatError, match="transform sequence not found"):
        read_sweep(img, masks=None, transforms=missing)
    from dc2core import compound_sweep
    from dc2core.errors import DC2Error

    with pytest.raises(DC2Error, match="apply to sweep files"):  # a Sweep object carries its own geometry
        compound_sweep(read_sweep(img, masks=None), transforms=str(short))


def test_transforms_flag_and_batch_manifest_column(tmp_path):
    from dc2core.cli import build_parser

    parser = build_parser()
    for cmd in ("compound", "reconstruct"):
        args = parser.parse_args([cmd, "x.seq.nrrd", "--out", "o", "--transforms", "t.seq.mha"])
        assert args.transforms == "t.seq.mha"
    with pytest.raises(SystemExit):  # one file per sweep: batch takes it from its manifest instead
        parser.parse_args(["batch", "d", "--out", "o", "--transforms", "t.seq.mha"])
    (tmp_path / "m.csv").write_text("case,path,transforms_path\na,a/Image_Reference-Sequence.seq.nrrd,"
                                    "a/ImageToReference-Sequence.seq.mha\nb,b.igs.mha,\n")
    a, b = list_cases(tmp_path / "m.csv")
    assert a["transforms"] == str(tmp_path / "a/ImageToReference-Sequence.seq.mha") and b["transforms"] is None


def test_batch_manifest_transforms_path_column(tmp_path):
    from dc2core.batch import run_batch
    from dc2core.estimators import LinearMotion
    from dc2core.options import Options

    _slicer_named(tmp_path / "scene", "StylusToReference")  # two candidates: nothing is guessed
    (tmp_path / "m.csv").write_text(
        "case,path,transforms_path\n"
        "given,scene/Image_Reference-Sequence.seq.nrrd,scene/ImageToReference-Sequence.seq.mha\n"
        "none,scene/Image_Reference-Sequence.seq.nrrd,\n")
    model = LinearMotion(np.array([0, 0, 0.5, 0, 0, 0.0])).save(tmp_path / "lin.json")
    s = run_batch(tmp_path / "m.csv", tmp_path / "out", progress_format="none",
                  options=Options(model=str(model), segmentation="none"))
    assert (s["ok"], s["failed"]) == (1, 1)
    rep = json.loads((tmp_path / "out" / "given" / "report.json").read_text())
    assert rep["pixel_spacing_mm"] == pytest.approx(SP) and "metrics_vs_tracking" in rep  # its poses were read
    failed = (tmp_path / "out" / "manifest.csv").read_text().splitlines()[2]
    assert "placeholder" in failed and "StylusToReference-Sequence.seq.mha" in failed


# ---------------------------------------------------------------------------------------------
# F3: the 1 x 1 mm placeholder geometry, --pixel-spacing
# ---------------------------------------------------------------------------------------------

def test_placeholder_geometry_is_flagged_and_pixel_spacing_replaces_it(tmp_path):
    img = _image_sequence(tmp_path / "cine.seq.nrrd", _frames())
    s = read_sweep(img, masks=None)
    assert s.spacing == (1.0, 1.0) and s.meta["spacing_placeholder"] and s.meta["spacing_source"] == "space directions"
    assert "looks like a placeholder" in s.meta["note"]
    with pytest.raises(SweepError, match="is a placeholder .*pass --pixel-spacing SX SY") as e:
        require_metric_spacing(s)
    assert str(e.value).startswith(f"{img}: ")
    given = read_sweep(img, masks=None, spacing=(0.3, 0.3))
    assert given.spacing == (0.3, 0.3) and not given.meta["spacing_placeholder"]
    assert given.meta["spacing_source"] == "spacing=" and require_metric_spacing(given) is given
    # rigid ImageToReference transforms keep the scale of the image geometry: the same rules
    _transform_sequence(tmp_path / "cine_transforms.seq.mha", "ImageToReference", PROBE)
    s = read_sweep(img, masks=None)
    assert s.poses is not None and s.meta["spacing_placeholder"]
    given = read_sweep(img, masks=None, spacing=SP)
    assert given.spacing == SP and not given.meta["spacing_placeholder"]
    np.testing.assert_allclose(given.poses, s.poses)  # the pixel size does not move the frames
    # a pixel-scaled one carries the scale: not a placeholder, and spacing= must agree with it
    _transform_sequence(tmp_path / "cine_transforms.seq.mha", "ImageToReference", [p @ CAL for p in PROBE])
    s = read_sweep(img, masks=None)
    assert s.spacing == pytest.approx(SP) and not s.meta["spacing_placeholder"]
    assert read_sweep(img, masks=None, spacing=SP).spacing == pytest.approx(SP)
    with pytest.raises(SweepError, match="disagrees with the ImageToReferenceTransform pixel scale"):
        read_sweep(img, masks=None, spacing=(0.5, 0.5))


def test_cli_reconstruct_refuses_the_placeholder_and_takes_pixel_spacing(tmp_path, capsys):
    img = _image_sequence(tmp_path / "s3.seq.nrrd", _frames(t=16))
    out = tmp_path / "out"
    rc, err = _cli(["reconstruct", img, "--out", out, "--no-segmentation"], capsys)
    _refused(rc, err, out, str(img), "placeholder", "--pixel-spacing")
    rc, err = _cli(["reconstruct", img, "--pixel-spacing", "0.3", "0.3", "--out", out, "--no-segmentation"], capsys)
    assert rc == 0, err
    assert json.loads((out / "report.json").read_text())["pixel_spacing_mm"] == [0.3, 0.3]


def test_a_time_guess_is_not_made_beside_another_image_sequence(tmp_path):
    """Recordings all start near 0 s: with two image sequences in the folder, the lone transform
    sequence (another item count) could be either's, so it is not paired by guess."""
    times = [k / 60 for k in range(3 * T)]
    img, tp = _tracker(tmp_path / "scene", times)
    assert read_sweep(img, masks=None).poses is not None  # alone: paired by time
    _image_sequence(tmp_path / "scene" / "Webcam-Sequence.seq.nrrd", _frames())
    s = read_sweep(img, masks=None)
    assert s.poses is None and "is not paired" in s.meta["transforms_missing"]
    np.testing.assert_allclose(read_sweep(img, masks=None, transforms=tp).poses, TRUTH, atol=1e-6)
