"""simulate_sweep: determinism, geometry, masks against the phantom, motion ranges, bad input."""
import numpy as np
import pytest

from dc2core.errors import DC2Error
from dc2core.geometry import poses_to_params
from dc2core.simulate import ProbeConfig, simulate_sweep
from dc2core.simulate.phantom import sample_phantom
from dc2core.sweep import check_rigid

SMALL = dict(n_frames=12, height=96, width=128)


@pytest.fixture(scope="module")
def case():
    return simulate_sweep(5, **SMALL)


def test_shapes_and_types(case):
    assert case.frames.shape == (12, 96, 128) and case.frames.dtype == np.uint8
    assert case.masks.shape == case.frames.shape and case.masks.dtype == np.uint8
    assert case.poses.shape == (12, 4, 4)
    assert case.field.shape == (96, 128) and case.field.dtype == bool
    assert case.spacing[0] == case.spacing[1] > 0
    for key in ("patient_id", "prostate_cc", "seed", "probe"):
        assert key in case.meta
    assert 15 <= case.meta["prostate_cc"] <= 80
    # nothing drawn outside the fan
    assert case.frames[:, ~case.field].max() == 0
    assert case.masks[:, ~case.field].max() == 0


def test_deterministic_for_a_seed(case):
    again = simulate_sweep(5, **SMALL)
    np.testing.assert_array_equal(again.frames, case.frames)
    np.testing.assert_array_equal(again.masks, case.masks)
    np.testing.assert_allclose(again.poses, case.poses)
    other = simulate_sweep(6, **SMALL)
    assert not np.array_equal(other.frames, case.frames)


def test_poses_rigid_and_motion_small(case):
    check_rigid(case.poses)
    p = poses_to_params(case.poses)
    assert np.abs(p[:, :3]).max() < 3.0       # mm per frame
    assert np.abs(p[:, 3:]).max() < 3.0       # degrees per frame
    assert np.abs(p).mean() < 0.5


def test_gland_seen_and_masks_match_phantom(case):
    assert case.masks[len(case.masks) // 2].sum() > 50
    ph = sample_phantom(case.meta["patient_seed"])
    sx, sy = case.spacing
    for t in (0, 6, 11):
        ii, jj = np.nonzero(np.ones(case.frames.shape[1:], bool))
        pts = np.stack([jj * sx, ii * sy, np.zeros_like(ii), np.ones_like(ii)], 1).astype(float)
        world = (case.poses[t] @ pts.T).T[:, :3]
        inside = ph.prostate_inside(world).reshape(case.frames.shape[1:]) & case.field
        np.testing.assert_array_equal(case.masks[t].astype(bool), inside)


@pytest.mark.parametrize("kwargs", [
    dict(n_frames=-1), dict(n_frames=0), dict(n_frames=2.5), dict(height=8), dict(width=0),
])
def test_bad_arguments_raise(kwargs):
    args = {**SMALL, **kwargs}
    with pytest.raises(DC2Error):
        simulate_sweep(1, **args)


@pytest.mark.parametrize("overrides", [
    {"fan_angle_deg": 190}, {"fan_angle_deg": 0}, {"depth_mm": 0}, {"center_frequency_mhz": -3},
    {"radius_mm": float("nan")}, {"no_such_setting": 1}, {"depth_mm": "deep"},
])
def test_bad_probe_settings_raise(overrides):
    with pytest.raises(DC2Error):
        ProbeConfig().with_overrides(overrides)
