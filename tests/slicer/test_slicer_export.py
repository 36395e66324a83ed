"""SlicerDC2Lib.export: Slicer arrays -> a dc2 input file, read back with dc2core's own reader."""
import numpy as np
import pytest
from slicer_testlib import tracked_sweep

from dc2core.io import read_sweep
from SlicerDC2Lib import export

F = np.diag([-1.0, -1.0, 1.0, 1.0])


@pytest.mark.parametrize("arrays, shape, dtype", [
    ([np.zeros((1, 4, 5), np.uint8)] * 3, (3, 4, 5), np.uint8),         # frame nodes (1, H, W)
    ([np.zeros((4, 5), np.int16)] * 2, (2, 4, 5), np.float32),           # (H, W), cast to float32
    ([np.zeros((1, 4, 5, 3), np.uint8)] * 2, (2, 4, 5), np.uint8),      # RGB frame nodes
    (np.zeros((6, 4, 5), np.float64), (6, 4, 5), np.float32),            # one volume: slices = frames
])
def test_frames_from_arrays(arrays, shape, dtype):
    frames = export.frames_from_arrays(arrays)
    assert frames.shape == shape and frames.dtype == dtype


def test_rgb_to_grey_luma():
    rgb = np.zeros((1, 2, 2, 3), np.uint8)
    rgb[..., 1] = 200
    assert export.frames_from_arrays([rgb])[0, 0, 0] == 117  # 0.587 x 200 = 117.4
    from dc2core.io._common import to_gray

    rgb[..., 1] = 201  # 117.987: rounded to 118 as dc2core's readers round it (it was truncated to 117)
    assert export.frames_from_arrays([rgb])[0, 0, 0] == 118 == to_gray(rgb[0])[0, 0]


@pytest.mark.parametrize("arrays, match", [
    ([], "no frames"),
    ([np.zeros((4, 5)), np.zeros((4, 6))], "one size"),
    ([np.zeros((2, 4, 5))], "frame 0"),
])
def test_bad_frames(arrays, match):
    with pytest.raises(ValueError, match=match):
        export.frames_from_arrays(arrays)


def test_masks_must_match_frames():
    with pytest.raises(ValueError, match="same number"):
        export.masks_from_arrays([np.zeros((1, 4, 5))] * 2, (3, 4, 5))
    m = export.masks_from_arrays([np.full((1, 4, 5), 7, np.uint8)], (1, 4, 5))
    assert m.dtype == np.uint8 and m.max() == 1


def test_frame_to_world_lps_known_answer():
    """A frame node Slicer shows at RAS M @ ijk is, for dc2, the LPS pose M' with pixel (i, j)
    at (j*sx, i*sy, 0) in the image frame."""
    sx, sy = 0.25, 0.4
    m = np.eye(4)
    m[:3, :3] = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]) @ np.diag([sx, sy, 1.0])
    m[:3, 3] = [3.0, -4.0, 5.0]
    pose = export.frame_to_world_lps(m, (sx, sy))
    i, j = 7, 2
    np.testing.assert_allclose(pose @ [j * sx, i * sy, 0, 1], F @ m @ [j, i, 0, 1], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
    # Slicer's default frame geometry for an ITK frame with identity direction: pose = identity
    np.testing.assert_allclose(export.frame_to_world_lps(np.diag([-sx, -sy, 1, 1]), (sx, sy)), np.eye(4))


def test_write_sweep_file_round_trip_through_dc2s_reader(tmp_path):
    sweep = tracked_sweep()
    exported = export.write_sweep_file(tmp_path, list(sweep.frames[:, None]), sweep.spacing,
                                       poses_lps=sweep.poses, masks=sweep.masks, name="from_slicer")
    assert exported.path.name == "from_slicer.igs.mha"
    assert exported.mask_path is not None and exported.mask_path.is_file()
    back = read_sweep(exported.path)  # masks="auto" finds NAME_mask.igs.mha
    np.testing.assert_array_equal(back.frames, sweep.frames)
    np.testing.assert_allclose(back.spacing, sweep.spacing)
    np.testing.assert_allclose(back.poses, sweep.poses, atol=1e-6)
    np.testing.assert_array_equal(back.masks, sweep.masks)


def test_write_untracked_sweep(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (5, 8, 9), dtype=np.uint8)
    exported = export.write_sweep_file(tmp_path, frames, (0.3, 0.3))
    back = read_sweep(exported.path)
    assert exported.mask_path is None and back.poses is None and back.masks is None
    np.testing.assert_array_equal(back.frames, frames)


# -- frame_geometry: a SlicerIGT scene's frames (1 x 1 mm images under ImageToProbe under a recorded
# ProbeToReference) as the module hands them to dc2. Known answers, independent of the split.
from dc2core.errors import SweepError  # noqa: E402
from dc2core.geometry import params_to_matrix  # noqa: E402

SP = (0.3, 0.25)  # the real pixel size, carried only by the ImageToProbe calibration
T, H, W = 6, 80, 64  # 20 mm deep at 0.25 mm
CAL_RIGID = params_to_matrix([4.0, -2.0, 11.0, 10.0, -5.0, 88.0])  # image frame (mm) -> probe
CAL = CAL_RIGID @ np.diag([SP[0], SP[1], 1.0, 1.0])  # as PLUS / Slicer hold ImageToProbe: pixels -> probe mm
PROBE = params_to_matrix([[5.0 + 0.2 * k, -3.0, 40.0 + 0.8 * k, 2.0 * k, 1.0, -0.5 * k] for k in range(T)])
REF_TO_RAS = params_to_matrix([100.0, 20.0, -30.0, 0.0, 0.0, 180.0])  # a static transform above the tracker
IGT = (("ImageToProbe", False), ("ProbeToReference", True), ("ReferenceToRAS", False))
IJK = np.tile(np.eye(4), (T, 1, 1))  # an OpenIGTLink image from PLUS: 1 x 1 mm, identity IJKToRAS


def _shown(world, ijk, i, j):
    """Where Slicer shows pixel (row i, col j) of each frame, LPS."""
    return np.stack([F @ world[k] @ ijk[k] @ [j, i, 0.0, 1.0] for k in range(len(world))])


def _posed(g, i, j):
    """Where dc2 puts pixel (row i, col j) of each frame, LPS."""
    a = np.eye(4) if g.image_affine is None else g.image_affine
    return np.stack([p @ a @ [j * g.spacing[0], i * g.spacing[1], 0.0, 1.0] for p in g.poses_lps])


def test_frame_geometry_of_a_slicerigt_scene_takes_the_whole_chain():
    world = REF_TO_RAS @ PROBE @ CAL  # every transform above the image, the recorded one per frame
    g = export.frame_geometry(IJK, world, height=H, name="Image_Reference", transforms=IGT, use_tracking=True)
    np.testing.assert_allclose(g.spacing, SP, rtol=1e-9)
    assert g.image_affine is None and "ImageToProbe" in g.source
    for i, j in [(0, 0), (H - 1, W - 1), (17, 40)]:
        np.testing.assert_allclose(_posed(g, i, j), _shown(world, IJK, i, j), atol=1e-9)
    np.testing.assert_allclose(g.poses_lps, F @ REF_TO_RAS @ PROBE @ CAL_RIGID, atol=1e-9)
    untracked = export.frame_geometry(IJK, world, height=H, transforms=IGT, use_tracking=False)
    assert untracked.poses_lps is None and untracked.spacing == g.spacing
    static_only = export.frame_geometry(IJK, (REF_TO_RAS @ CAL)[None], height=H,
                                        transforms=(("ImageToProbe", False), ("ReferenceToRAS", False)),
                                        use_tracking=True)
    assert static_only.poses_lps is None and "no transform above" in static_only.notes[0]
    np.testing.assert_allclose(static_only.spacing, SP, rtol=1e-9)


def test_the_1_mm_placeholder_nothing_scales_is_refused_saying_what_to_set():
    with pytest.raises(SweepError, match="placeholder") as e:
        export.frame_geometry(IJK, PROBE, height=H, name="Image_Reference", transforms=IGT[1:2], use_tracking=True)
    for word in ("Image_Reference", "'ProbeToReference' (recorded)", "ImageToProbe", "Calibration", "Pixel spacing"):
        assert word in str(e.value), word
    with pytest.raises(SweepError, match="placeholder"):  # a plain volume (no parent) alike
        export.frame_geometry(IJK[:1], None, height=H)


def test_pixel_spacing_field_replaces_the_placeholder():
    g = export.frame_geometry(IJK, PROBE, height=H, transforms=IGT[1:2], use_tracking=True, pixel_spacing=SP)
    assert g.spacing == SP and g.source == "the Pixel spacing field"
    np.testing.assert_allclose(g.poses_lps, F @ PROBE, atol=1e-9)  # the image frame is where the 1 mm image was


def test_calibration_field_gives_the_chain_the_scene_lacks(tmp_path):
    cal_file = tmp_path / "ImageToProbe.txt"
    np.savetxt(cal_file, CAL)
    g = export.frame_geometry(IJK, REF_TO_RAS @ PROBE, height=H, transforms=IGT[1:], use_tracking=True,
                              calibration=cal_file)
    ref = export.frame_geometry(IJK, REF_TO_RAS @ PROBE @ CAL, height=H, transforms=IGT, use_tracking=True)
    np.testing.assert_allclose(g.spacing, SP, rtol=1e-9)
    np.testing.assert_allclose(g.poses_lps, ref.poses_lps, atol=1e-9)
    assert g.source == "the Calibration field"
    # and where the scene already holds one, it is refused (named, or any transform that scales the pixels)
    with pytest.raises(SweepError, match="already sits under 'ImageToProbe'"):
        export.frame_geometry(IJK, REF_TO_RAS @ PROBE @ CAL, height=H, transforms=IGT, calibration=cal_file)
    with pytest.raises(SweepError, match="transforms that scale its pixels"):
        export.frame_geometry(IJK, PROBE @ CAL, height=H, calibration=cal_file,
                              transforms=(("LinearTransform", False), ("ProbeToReference", True)))
    with pytest.raises(SweepError, match="already does"):  # pixel-scaled calibration over real pixel sizes
        export.frame_geometry(np.tile(np.diag([-0.3, -0.3, 1.0, 1.0]), (T, 1, 1)), PROBE, height=H,
                              transforms=IGT[1:2], calibration=cal_file)


def test_pixel_spacing_must_agree_with_a_scale_the_scene_brings():
    world = PROBE @ CAL
    with pytest.raises(SweepError, match="disagrees"):
        export.frame_geometry(IJK, world, height=H, transforms=IGT[:2], pixel_spacing=(0.5, 0.5))
    g = export.frame_geometry(IJK, world, height=H, transforms=IGT[:2], pixel_spacing=(0.301, 0.251))
    np.testing.assert_allclose(g.spacing, SP, rtol=1e-9)  # the scene's, within 1 %


def test_real_image_geometry_without_transforms():
    ijk = np.tile(np.diag([-0.4, -0.45, 1.0, 1.0]), (3, 1, 1))  # Slicer's IJKToRAS of an ITK frame
    g = export.frame_geometry(ijk, None, height=H, use_tracking=True)
    np.testing.assert_allclose(g.spacing, (0.4, 0.45))
    assert g.poses_lps is None and g.image_affine is None


def test_a_non_rigid_calibration_reaches_dc2_tracked_and_untracked(tmp_path):
    """fCal's few per cent of shear: folded into the tracked export's ImageToReference, written as
    --calibration for an untracked one; dc2core's reader gets the same pixel -> mm map back."""
    shear = np.eye(4)
    shear[0, 1] = 0.03
    cal = CAL_RIGID @ shear @ np.diag([SP[0], SP[1], 1.0, 1.0])
    world = PROBE @ cal
    g = export.frame_geometry(IJK, world, height=H, transforms=IGT[:2], use_tracking=True)
    assert g.image_affine is not None
    for i, j in [(0, 0), (H - 1, W - 1)]:
        np.testing.assert_allclose(_posed(g, i, j), _shown(world, IJK, i, j), atol=1e-9)
    frames = np.random.default_rng(0).integers(0, 255, (T, H, W), dtype=np.uint8)
    tracked = export.write_sweep_file(tmp_path / "t", frames, g.spacing, poses_lps=g.poses_lps,
                                      image_affine=g.image_affine)
    assert tracked.calibration is None and tracked.pixel_spacing is None
    back = read_sweep(tracked.path)
    np.testing.assert_allclose(back.pixel_to_world(), F @ world, atol=1e-5)
    u = export.frame_geometry(IJK, world, height=H, transforms=IGT[:2])
    untracked = export.write_sweep_file(tmp_path / "u", frames, u.spacing, image_affine=u.image_affine)
    assert untracked.calibration is not None and untracked.pixel_spacing is None
    back = read_sweep(untracked.path, calibration=untracked.calibration)
    assert back.poses is None
    np.testing.assert_allclose(back.spacing, u.spacing, rtol=1e-9)  # the sheared column's norm: 0.25 * 1.00045
    np.testing.assert_allclose(back.image_affine, u.image_affine, atol=1e-9)
    rigid_untracked = export.write_sweep_file(tmp_path / "r", frames, SP)
    assert rigid_untracked.pixel_spacing == SP and rigid_untracked.calibration is None
