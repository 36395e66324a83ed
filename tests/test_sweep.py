import numpy as np
import pytest

from dc2core import geometry as g
from dc2core.errors import SweepError
from dc2core.sweep import Sweep


def make(t=4, **kw):
    return Sweep(frames=np.zeros((t, 8, 10), np.uint8), spacing=(0.2, 0.3), **kw)


def test_valid_sweep():
    s = make(poses=g.integrate(np.zeros((3, 6))), masks=np.ones((4, 8, 10)), timestamps=np.arange(4.0))
    assert s.n_frames == 4 and s.shape == (8, 10) and s.tracked
    assert s.masks.dtype == np.uint8
    assert s.subset(slice(1, 3)).n_frames == 2


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(spacing=(0.0, 0.3)), "spacing"),
        (dict(spacing=(0.2,)), "spacing"),
        (dict(poses=np.tile(np.eye(4), (3, 1, 1))), r"\(4, 4, 4\)"),
        (dict(masks=np.zeros((4, 8, 9))), "masks"),
        (dict(field=np.zeros((8, 11))), "field"),
        (dict(timestamps=np.arange(3.0)), "timestamps"),
    ],
)
def test_bad_fields_raise(kw, msg):
    base = dict(frames=np.zeros((4, 8, 10), np.uint8), spacing=(0.2, 0.3))
    base.update(kw)
    with pytest.raises(SweepError, match=msg):
        Sweep(**base)


def test_non_rigid_nan_and_reflection_poses_raise():
    poses = np.tile(np.eye(4), (4, 1, 1))
    sheared = poses.copy()
    sheared[2, 0, 1] = 0.2
    with pytest.raises(SweepError, match="frame pose 2 is not rigid"):
        make(poses=sheared)
    nan = poses.copy()
    nan[1, 0, 3] = np.nan
    with pytest.raises(SweepError, match="NaN"):
        make(poses=nan)
    refl = poses.copy()
    refl[3, 0, 0] = -1
    with pytest.raises(SweepError, match="reflection"):
        make(poses=refl)


def test_require_helpers():
    s = make(t=2)
    with pytest.raises(SweepError, match="at least 7 frames"):
        s.require_frames(7, why="DC2-Net with N=7")
    with pytest.raises(SweepError, match="no tracking"):
        s.require_poses(why="compounding")
