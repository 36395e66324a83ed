"""benchmarks/gland_ruler.py: the gland's width and length on masks of known geometry."""
import numpy as np
import pytest

from benchmarks.gland_ruler import gland_extent, scaled


def _sphere(t=41, step=0.5, radius=8.0, px=0.25, shape=(96, 96)):
    """Masks of a sphere of ``radius`` mm centred in the frames, swept at ``step`` mm per frame."""
    yy, xx = (np.mgrid[:shape[0], :shape[1]] - 47.5) * px
    zs = (np.arange(t) - (t - 1) / 2) * step
    return np.stack([xx ** 2 + yy ** 2 <= radius ** 2 - z ** 2 for z in zs])


def test_width_and_length_of_a_sphere_swept_along_the_elevation():
    masks = _sphere()
    push = np.zeros((40, 6))
    push[:, 2] = 0.5  # 0.5 mm along the plane's normal per gap
    width, length, whole = gland_extent(masks, (0.25, 0.25), push)
    assert whole
    assert width == pytest.approx(16.0, abs=0.5)            # the diameter, in the widest frame
    shown = np.flatnonzero(masks.reshape(41, -1).sum(1) >= 20)
    assert length == pytest.approx((shown[-1] - shown[0]) * 0.5)   # first to last frame that shows it
    assert 14.0 < length <= 16.0
    # the same sweep read at half the speed: half the length, the same width
    assert gland_extent(masks, (0.25, 0.25), push / 2)[1] == pytest.approx(length / 2)
    # a sweep that stops in the gland's middle does not cross it
    assert not gland_extent(masks[:21], (0.25, 0.25), push[:20])[2]
    assert gland_extent(np.zeros((10, 8, 8), bool), (1, 1), np.zeros((9, 6))) is None


def test_scaled_changes_the_push_and_the_tilt_only():
    est = np.arange(12.0).reshape(2, 6)
    out = scaled(est, 2.0)
    assert np.array_equal(out[:, [0, 1, 4, 5]], est[:, [0, 1, 4, 5]])
    assert np.array_equal(out[:, [2, 3]], 2 * est[:, [2, 3]]) and np.array_equal(est, np.arange(12.0).reshape(2, 6))
