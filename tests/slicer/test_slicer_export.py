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
    assert export.frames_from_arrays([rgb])[0, 0, 0] == int(0.587 * 200)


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
