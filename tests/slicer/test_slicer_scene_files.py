"""A saved Slicer scene (``.mrb`` / ``.mrml``) read by dc2, against the scene's own answer.

``make_slicer_scene.py`` (beside this file) builds a SlicerIGT recording with Slicer's own classes
under ``DC2_SLICER_PY`` (slicer-core), saves it with ``vtkMRMLScene::WriteToMRB`` and records where
Slicer's sequence browser puts three pixels of every frame. dc2 must put them at the same place.
"""
import json
import os
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep

SLICER_PY = os.environ.get("DC2_SLICER_PY")
HERE = Path(__file__).resolve().parent
F = np.diag([-1.0, -1.0, 1.0, 1.0])
needs_slicer = pytest.mark.skipif(not SLICER_PY, reason="set DC2_SLICER_PY to a Python with the slicer-core wheel "
                                                        "(tests/slicer/test_slicer_mrml.py)")


def _scene(folder: Path, *extra):
    if not Path(SLICER_PY).exists():
        pytest.fail(f"DC2_SLICER_PY={SLICER_PY} does not exist")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    mrb, answer = folder / "Recording.mrb", folder / "slicer.json"
    r = subprocess.run([SLICER_PY, str(HERE / "make_slicer_scene.py"), str(mrb), str(answer), *extra], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return mrb, json.loads(answer.read_text())


def _placed(sweep, k, pixels):
    """RAS positions of pixels (i, j) of frame k as dc2 places them."""
    sx, sy = sweep.spacing
    affine = sweep.image_affine if sweep.image_affine is not None else np.eye(4)
    a = F @ sweep.poses[k] @ affine @ np.diag([sx, sy, 1.0, 1.0])
    return [(a @ [i, j, 0, 1])[:3] for i, j in pixels]


@needs_slicer
def test_a_bundle_places_every_frame_where_slicer_does(tmp_path):
    mrb, truth = _scene(tmp_path)
    t, h, w = truth["shape"]
    s = read_sweep(mrb, masks=None)
    assert s.n_frames == t and s.frames.shape == (t, h, w) and s.name == "Recording"
    assert s.spacing == pytest.approx((0.3, 0.25)) and s.meta["format"] == "slicer-scene"
    assert s.meta["pose_source"] == "ImageToProbe <- ProbeToReference <- ReferenceToRas"
    np.testing.assert_allclose(s.timestamps, [f["index"] for f in truth["frames"]])
    for k, f in enumerate(truth["frames"]):
        # 1e-4 mm: Slicer writes the transform sequence's matrices to 6 significant digits
        np.testing.assert_allclose(_placed(s, k, [(0, 0), (w - 1, 0), (0, h - 1)]), f["ras"], atol=1e-4)
    paired = next(x for x in s.meta["read_warnings"] if "paired by index value" in x)
    assert f"{t} images, {2 * t} transforms; {t} frames at a transform's own time" in paired
    # the same scene saved as a folder (.mrml + Data/): read the same
    folder = tmp_path / "unpacked"
    with zipfile.ZipFile(mrb) as zf:
        zf.extractall(folder)
    (mrml,) = folder.glob("*/*.mrml")
    s2 = read_sweep(mrml, masks=None)
    np.testing.assert_allclose(s2.poses, s.poses)
    np.testing.assert_array_equal(s2.frames, s.frames)


@needs_slicer
def test_cli_compounds_a_bundle_and_chooses_among_image_sequences(tmp_path, capsys):
    from dc2core.io.slicer_scene import scene_images

    mrb, truth = _scene(tmp_path, "--two-images")
    assert scene_images(mrb) == ["Image_Reference-Sequence", "Webcam-Sequence"]
    with pytest.raises(SweepError, match="2 image sequences .*Image_Reference-Sequence, Webcam-Sequence.*--scene-image"):
        read_sweep(mrb, masks=None)
    out = tmp_path / "out"
    rc = main(["compound", str(mrb), "--out", str(out), "--no-segmentation", "--voxel-size", "0.5",
               "--progress-format", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists() and "--scene-image" in err
    rc = main(["compound", str(mrb), "--scene-image", "Image_Reference-Sequence", "--out", str(out),
               "--no-segmentation", "--voxel-size", "0.5", "--progress-format", "none"])
    assert rc == 0, capsys.readouterr().err
    r = json.loads((out / "report.json").read_text())
    assert r["pixel_spacing_mm"] == pytest.approx([0.3, 0.25]) and r["frames"] == truth["shape"][0]
    assert r["input_format"] == "slicer-scene" and r["pixel_spacing_source"] == "space directions"
    # the webcam sequence is under no transform: untracked, which compounding refuses
    rc = main(["compound", str(mrb), "--scene-image", "Webcam-Sequence", "--out", str(tmp_path / "o2"),
               "--no-segmentation", "--progress-format", "none"])
    assert rc == 2 and "under no recorded transform" in capsys.readouterr().err


@needs_slicer
@pytest.mark.parametrize("variant, pose_source", [
    # file names with spaces, '%' and non-ASCII letters: Slicer URL-encodes them in the MRML (%20, %25)
    ("--odd-names", "Image To Probe é <- Probe 50% ToReference <- ReferenceToRas"),
    # a generic vtkMRMLTransformNode holding a matrix (what a registration such as Elastix creates)
    ("--generic-top", "ImageToProbe <- ProbeToReference <- ReferenceToRas"),
    # ReferenceToRas recorded too, its playback unchecked: Slicer leaves the proxy as saved, a fixed transform
    ("--top-not-played", "ImageToProbe <- ProbeToReference <- ReferenceToRas"),
], ids=["odd-names", "generic-top", "top-not-played"])
def test_scene_variants_place_every_frame_where_slicer_does(tmp_path, variant, pose_source):
    mrb, truth = _scene(tmp_path, variant)
    t, h, w = truth["shape"]
    s = read_sweep(mrb, masks=None)
    assert s.n_frames == t and s.spacing == pytest.approx((0.3, 0.25)) and s.meta["pose_source"] == pose_source
    for k, f in enumerate(truth["frames"]):
        np.testing.assert_allclose(_placed(s, k, [(0, 0), (w - 1, 0), (0, h - 1)]), f["ras"], atol=1e-4)


@needs_slicer
def test_a_change_of_depth_during_the_recording_is_refused_naming_the_item(tmp_path):
    mrb, _ = _scene(tmp_path, "--depth-change")  # the spacing changed mid-recording: Slicer writes a .seq.mrb
    with zipfile.ZipFile(mrb) as zf:
        assert any(n.endswith("Image_Reference-Sequence.seq.mrb") for n in zf.namelist())
    with pytest.raises(SweepError, match=r"Recording\.mrb: the image sequence's pixel spacing changes during the "
                                         r"recording \(0\.3 x 0\.25 mm, then 0\.4 x 0\.35 mm at item 3, index value "
                                         r"0\.150"):
        read_sweep(mrb, masks=None)


def _rot_x(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


@needs_slicer
def test_poses_embedded_in_each_images_geometry_as_openigtlink_gives_them(tmp_path):
    """PLUS sends ImageToReference in each IMAGE message (EmbeddedTransformToFrame), OpenIGTLinkIF
    puts it in the volume's IJKToRAS, and Slicer records a sequence whose items differ in geometry:
    saved item by item (.seq.mrb). Each frame's own geometry is its pose, as Slicer shows it; the
    sequence bundle alone (saved without the scene) is read the same, without the scene's ReferenceToRas."""
    mrb, truth = _scene(tmp_path, "--embedded-pose")
    t, h, w = truth["shape"]
    s = read_sweep(mrb, masks=None)
    assert s.n_frames == t and s.spacing == pytest.approx((0.3, 0.25))
    assert s.meta["pose_source"] == "IJKToRAS per frame <- ReferenceToRas"
    np.testing.assert_allclose(s.timestamps, [f["index"] for f in truth["frames"]])
    for k, f in enumerate(truth["frames"]):
        np.testing.assert_allclose(_placed(s, k, [(0, 0), (w - 1, 0), (0, h - 1)]), f["ras"], atol=1e-4)
    alone = tmp_path / "Image_Reference-Sequence.seq.mrb"
    with zipfile.ZipFile(mrb) as zf:
        (member,) = [n for n in zf.namelist() if n.endswith(".seq.mrb")]
        alone.write_bytes(zf.read(member))
    s2 = read_sweep(alone, masks=None)
    assert s2.name == "Image_Reference-Sequence"
    np.testing.assert_array_equal(s2.frames, s.frames)
    top = _rot_x(90.0)
    top[:3, 3] = [1.0, 2.0, 3.0]  # make_slicer_scene.py's ReferenceToRas, which the bundle alone lacks
    for k, f in enumerate(truth["frames"]):
        ref = [(np.linalg.inv(top) @ [*x, 1.0])[:3] for x in f["ras"]]
        np.testing.assert_allclose(_placed(s2, k, [(0, 0), (w - 1, 0), (0, h - 1)]), ref, atol=1e-4)


@needs_slicer
def test_a_calibration_file_lost_from_the_scene_folder_is_taken_from_the_mrml_as_slicer_does(tmp_path):
    """Slicer writes each linear transform's matrix into the MRML too; when the .h5 is gone it keeps
    that matrix (slicer-core's vtkMRMLScene::Connect reports the failed read, the node holds the
    MRML's matrix). So the scene, its ImageToProbe .h5 deleted, still places every frame where
    Slicer did, with a warning."""
    mrb, truth = _scene(tmp_path)
    t, h, w = truth["shape"]
    folder = tmp_path / "unpacked"
    with zipfile.ZipFile(mrb) as zf:
        zf.extractall(folder)
    (mrml,) = folder.glob("*/*.mrml")
    (cal,) = [f for f in mrml.parent.rglob("ImageToProbe*") if f.suffix.lower() in (".h5", ".tfm", ".txt")]
    cal.unlink()
    s = read_sweep(mrml, masks=None)
    for k, f in enumerate(truth["frames"]):
        np.testing.assert_allclose(_placed(s, k, [(0, 0), (w - 1, 0), (0, h - 1)]), f["ras"], atol=1e-4)
    assert any("ImageToProbe" in x and "saved in the MRML is used instead" in x for x in s.meta["read_warnings"])
