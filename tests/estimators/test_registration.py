"""In-plane registration: known answers on frames resampled from a speckle volume along known
motions (the project's motion convention, anisotropic pixels, rotation about an off-origin
point), the estimator through the protocol and its JSON file."""
import numpy as np
import pytest
from scipy import ndimage

from dc2core.errors import DC2Error
from dc2core.estimators import load_estimator
from dc2core.estimators.registration import (RegistrationConfig, RegistrationEstimator, params_to_warp,
                                             register_sweep, warp_to_params, working_grid)
from dc2core.geometry import integrate, matrix_to_params, params_to_matrix
from dc2core.sweep import Sweep
from dc2core.training.synthetic import fan_mask

VOXEL = 0.15
ORIGIN = np.array([-4.0, -4.0, -2.0])  # world (x, y, z) mm of voxel (0, 0, 0)
SHAPE = (64, 96)


@pytest.fixture(scope="module")
def volume():
    """Speckle (~0.3 mm) times a smooth echogenicity (structures of a few mm), (z, y, x)."""
    rng = np.random.default_rng(3)
    shape = (28, 150, 240)
    re = ndimage.gaussian_filter(rng.normal(size=shape), 2.0)
    im = ndimage.gaussian_filter(rng.normal(size=shape), 2.0)
    tissue = np.exp(ndimage.gaussian_filter(rng.normal(size=shape), (4, 12, 12)) * 40)
    return (np.hypot(re, im) * tissue).astype(np.float32)


def render(vol, poses, spacing, shape=SHAPE):
    h, w = shape
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pts = np.stack([jj * spacing[0], ii * spacing[1], 0 * ii, 1 + 0 * ii], -1).reshape(-1, 4).astype(float)
    out = []
    for f in poses:
        idx = (((pts @ f.T)[:, :3] - ORIGIN) / VOXEL)[:, ::-1].T
        out.append(ndimage.map_coordinates(vol, idx, order=3, mode="nearest").reshape(h, w))
    out = np.array(out)
    return np.clip(out / np.percentile(out, 99.5) * 200, 0, 255).astype(np.float32)


def about(point, az_deg):
    """Motion rotating the frame by az about ``point`` (x, y) mm of the image frame."""
    c = np.eye(4)
    c[:2, 3] = point
    return matrix_to_params(c @ params_to_matrix([0, 0, 0, 0, 0, az_deg]) @ np.linalg.inv(c))


def sweep_of(vol, gaps, spacing, field=None):
    poses = integrate(np.asarray(gaps, float), anchor=params_to_matrix([1.0, 1.5, 0, 0, 0, 0]))
    return Sweep(render(vol, poses, spacing), spacing, poses=poses, field=field)


SPACINGS = [(0.25, 0.25), (0.3, 0.2)]
CASES = {
    "tx": [0.12, 0, 0, 0, 0, 0],
    "ty": [0, -0.1, 0, 0, 0, 0],
    "az about the origin": [0, 0, 0, 0, 0, 0.7],
    "az about the centre": list(about((12.0, 6.0), -0.9)),
    "all in-plane": [-0.08, 0.06, 0, 0, 0, 0.5],
    "with out-of-plane": [0.05, -0.04, 0.08, 0.3, -0.2, 0.4],
}


@pytest.mark.parametrize("spacing", SPACINGS, ids=["square", "anisotropic"])
@pytest.mark.parametrize("name", list(CASES))
def test_known_in_plane_motion(volume, spacing, name):
    gap = np.array(CASES[name])
    s = sweep_of(volume, [gap], spacing)
    reg = register_sweep(s.frames, spacing, np.ones(SHAPE, bool), RegistrationConfig(erode_mm=0.5))
    tx, ty, az = reg["params"][0]
    tol_mm = 0.01 if gap[2] == 0 else 0.025
    assert tx == pytest.approx(gap[0], abs=tol_mm), reg["params"]
    assert ty == pytest.approx(gap[1], abs=tol_mm), reg["params"]
    assert az == pytest.approx(gap[5], abs=0.03), reg["params"]
    assert reg["failed"] == []


def test_off_origin_rotation_has_the_translation_of_the_convention():
    """A rotation about the frame centre is, about the first pixel, a rotation plus a translation."""
    p = about((12.0, 6.0), 1.0)
    assert p[5] == pytest.approx(1.0)
    expect = np.array([12.0, 6.0]) - params_to_matrix(p)[:2, :2] @ [12.0, 6.0]
    np.testing.assert_allclose(p[:2], expect, atol=1e-12)
    assert abs(p[0]) > 0.05 and abs(p[1]) > 0.1


def test_estimator_on_a_fan_sweep(volume, tmp_path):
    """Several gaps, frames black outside a fan: the static fan border must not pull towards 0."""
    rng = np.random.default_rng(4)
    gaps = np.zeros((6, 6))
    gaps[:, 0] = rng.uniform(-0.15, 0.15, 6)
    gaps[:, 1] = rng.uniform(-0.1, 0.1, 6)
    gaps[:, 5] = rng.uniform(-0.6, 0.6, 6)
    gaps[:, 2] = 0.05
    fan = fan_mask(*SHAPE)
    s = sweep_of(volume, gaps, (0.3, 0.2))
    s = s.with_(frames=s.frames * fan, field=fan)
    est = RegistrationEstimator().predict(s.with_(poses=None))
    assert est.params.shape == (6, 6) and est.std is None and est.warnings == ()
    np.testing.assert_allclose(est.params[:, [0, 1]], gaps[:, [0, 1]], atol=0.03)
    np.testing.assert_allclose(est.params[:, 5], gaps[:, 5], atol=0.06)
    assert (est.params[:, 2:5] == 0).all()  # out-of-plane is not estimated by this row
    back = load_estimator(RegistrationEstimator(RegistrationConfig(levels=2)).save(tmp_path / "reg.json"))
    assert isinstance(back, RegistrationEstimator) and back.config.levels == 2
    assert back.describe()["kind"] == "registration"
    # without a field the fan detector finds it (the frames are black outside)
    again = RegistrationEstimator().predict(s.with_(poses=None, field=None))
    np.testing.assert_allclose(again.params, est.params, atol=0.01)


def test_warp_conversions_round_trip():
    w = params_to_warp(0.3, -0.2, 1.5, (0.25, 0.25))
    np.testing.assert_allclose(warp_to_params(w, 0.25), [0.3, -0.2, 1.5])
    g = working_grid((480, 640), (0.1, 0.15), max_side=640)
    assert g.pixel_mm == pytest.approx(0.15) and g.shape == (480, 427)
    assert g.scale == pytest.approx((1.5, 1.0))
    g = working_grid((480, 640), (0.2, 0.2), max_side=320)
    assert g.pixel_mm == pytest.approx(639 * 0.2 / 319) and g.shape[1] == 320


def test_bad_input():
    with pytest.raises(DC2Error, match="too small"):
        register_sweep(np.zeros((2, 20, 20), np.float32), (0.2, 0.2), np.ones((20, 20), bool))
    with pytest.raises(DC2Error, match="levels"):
        RegistrationConfig(levels=0)
    with pytest.raises(DC2Error, match="unknown registration settings"):
        RegistrationConfig.from_dict({"levls": 2})
    with pytest.raises(DC2Error, match="spacing"):
        working_grid((10, 10), (0.0, 0.2), 64)
