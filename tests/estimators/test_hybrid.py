"""The hybrid estimator (registration in-plane + calibrated decorrelation out-of-plane) on
frames resampled from a fully developed speckle volume along known motions."""
import numpy as np
import pytest
from scipy import ndimage

from dc2core.errors import DC2Error, SweepError
from dc2core.estimators import FITTED_KINDS, HybridEstimator, fit_estimator, load_estimator
from dc2core.estimators.decorrelation import MIN_FLOOR, DepthCurve, correlation_floor, fit_plane_map, patch_grid
from dc2core.geometry import integrate, params_to_matrix
from dc2core.sweep import Sweep

SPACING = (0.2, 0.2)
VOXEL = 0.1
ORIGIN = np.array([-2.0, -2.0, -4.0])
SHAPE = (64, 96)
SMALL = dict(patch_mm=2.4, n_depths=3, n_lateral=3)


@pytest.fixture(scope="module")
def volume():
    """Speckle ~0.4 mm along z (elevation) and ~0.25 mm in-plane, (z, y, x), 0.1 mm voxels."""
    rng = np.random.default_rng(0)
    shape, sigma = (90, 170, 235), (4.0, 2.5, 2.5)
    re = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    im = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    return np.hypot(re, im).astype(np.float32)


def render(vol, poses):
    h, w = SHAPE
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pts = np.stack([jj * SPACING[0], ii * SPACING[1], 0 * ii, 1 + 0 * ii], -1).reshape(-1, 4).astype(float)
    out = []
    for f in poses:
        idx = (((pts @ f.T)[:, :3] - ORIGIN) / VOXEL)[:, ::-1].T
        out.append(ndimage.map_coordinates(vol, idx, order=1, mode="reflect").reshape(h, w))
    out = np.array(out)
    return np.clip(out / out.mean() * 60, 0, 255).astype(np.float32)


def sweep_of(vol, gaps, start_z=-2.0):
    poses = integrate(np.asarray(gaps, float), anchor=params_to_matrix([0, 0, start_z, 0, 0, 0]))
    return Sweep(render(vol, poses), SPACING, poses=poses, field=np.ones(SHAPE, bool), name="synthetic")


def gaps(n, rng, tz=(0.05, 0.3), ax=(0.0, 0.0), tx=0.05, az=0.0):
    p = np.zeros((n, 6))
    p[:, 2] = rng.uniform(*tz, n)
    p[:, 3] = rng.uniform(*ax, n)
    p[:, 0] = rng.uniform(-tx, tx, n)
    p[:, 5] = rng.uniform(-az, az, n) if az else 0.0
    return p


@pytest.fixture(scope="module")
def calibration(volume):
    rng = np.random.default_rng(1)
    return [sweep_of(volume, gaps(24, rng, ax=(-0.8, 0.8), az=0.3)) for _ in range(3)]


@pytest.fixture(scope="module")
def hybrid(calibration):
    return HybridEstimator(**SMALL).fit(calibration)


def test_calibration_is_plausible(hybrid):
    assert len(hybrid.curves) == 3 and hybrid.sign == 1.0 and hybrid.sign_agreement == 1.0
    for c in hybrid.curves:
        assert np.all(np.diff(c.dist_mm) > 0) and np.all(np.diff(c.rho) <= 1e-12)
        assert 0.2 < c.sigma_mm < 0.7  # the speckle is ~0.4 mm long along z
    assert all(0 < v < 0.05 for v in hybrid.inplane_rms[:2])


@pytest.mark.parametrize("step", [0.1, 0.25])
def test_recovers_elevational_steps(volume, hybrid, step):
    p = np.zeros((16, 6))
    p[:, 2] = step
    est = hybrid.predict(sweep_of(volume, p).with_(poses=None))
    assert est.params[:, 2].mean() == pytest.approx(step, rel=0.2)
    assert np.abs(est.params[:, 3:5]).mean() < 1.0
    assert est.std.shape == (16, 6) and np.isfinite(est.std).all() and (est.std > 0).all()
    np.testing.assert_allclose(est.std[:, [0, 1, 5]], np.tile(hybrid.inplane_rms, (16, 1)))


def test_in_plane_rotation_is_compensated(volume, hybrid):
    """The patches are compared after the in-plane rotation is undone: a sweep that also turns
    by 0.6 degrees per frame gives the same elevational steps as one that does not."""
    p = np.zeros((14, 6))
    p[:, 2] = 0.15
    turned = p.copy()
    turned[:, 5] = 0.6
    plain = hybrid.predict(sweep_of(volume, p).with_(poses=None)).params
    rot = hybrid.predict(sweep_of(volume, turned).with_(poses=None)).params
    assert rot[:, 5].mean() == pytest.approx(0.6, abs=0.05)
    assert rot[:, 2].mean() == pytest.approx(plain[:, 2].mean(), rel=0.15)


def test_tilt_is_seen_in_the_depth_gradient(volume, hybrid):
    """A rotation about the lateral axis through the first row moves deep patches further: against
    a translation with the same displacement at mid-depth, the tilt comes out larger and tz smaller
    (both are pulled towards the calibration sweeps' motion by the plane's prior)."""
    tilt = np.zeros((16, 6))
    tilt[:, 2], tilt[:, 3] = 0.05, 0.6
    flat = np.zeros((16, 6))
    flat[:, 2] = 0.05 + np.sin(np.radians(0.6)) * 6.3  # the same z at the grid's middle row (6.3 mm deep)
    a = hybrid.predict(sweep_of(volume, tilt).with_(poses=None)).params.mean(0)
    b = hybrid.predict(sweep_of(volume, flat).with_(poses=None)).params.mean(0)
    assert a[3] - b[3] > 0.15 and b[2] - a[2] > 0.02
    assert 0.1 < a[3] < 0.8 and abs(b[3]) < 0.25
    # without the prior the depth gradient alone gives the tilt
    loose = HybridEstimator.from_dict({**hybrid.to_dict(), "prior_cov": (np.eye(3) * 1e6).tolist()})
    assert loose.predict(sweep_of(volume, tilt).with_(poses=None)).params[:, 3].mean() == pytest.approx(0.6, rel=0.25)


def test_sign_is_the_calibration_direction(volume, calibration):
    back = [Sweep(s.frames[::-1].copy(), SPACING, poses=s.poses[::-1].copy(), field=s.field) for s in calibration]
    model = HybridEstimator(**SMALL).fit(back)
    assert model.sign == -1.0
    p = np.zeros((8, 6))
    p[:, 2] = 0.15
    assert (model.predict(sweep_of(volume, p).with_(poses=None)).params[:, 2] < 0).all()  # the known limit


def test_json_round_trip_and_registry(hybrid, volume, calibration, tmp_path):
    hybrid.provenance = {"n_sweeps": 3}
    back = load_estimator(hybrid.save(tmp_path / "h.json"))
    assert isinstance(back, HybridEstimator) and back.describe()["provenance"] == {"n_sweeps": 3}
    p = np.zeros((5, 6))
    p[:, 2] = 0.12
    s = sweep_of(volume, p).with_(poses=None)
    np.testing.assert_allclose(back.predict(s).params, hybrid.predict(s).params)
    assert FITTED_KINDS["hybrid"] is HybridEstimator
    with pytest.raises(DC2Error, match="only 1 patches of 5.0 mm"):  # the default grid needs larger frames
        fit_estimator("hybrid", iter(calibration[:1]))


def test_gap_without_patches_falls_back_and_warns(hybrid, volume):
    p = np.zeros((4, 6))
    p[:, 2] = 0.15
    s = sweep_of(volume, p)
    frames = s.frames.copy()
    frames[2] = frames[2].mean()
    est = hybrid.predict(s.with_(frames=frames, poses=None))
    assert est.details["gaps_without_elevation"] == [1, 2]
    assert any("fewer than 3 usable patches" in w for w in est.warnings)
    np.testing.assert_allclose(est.params[1, 2:5], hybrid.fallback[2:5])


def test_spacing_mismatch_warns(hybrid, volume):
    hybrid.provenance = {"pixel_spacing_mm": [0.3, 0.3]}
    p = np.zeros((3, 6))
    p[:, 2] = 0.1
    est = hybrid.predict(sweep_of(volume, p).with_(poses=None))
    assert any("pixel spacing" in w for w in est.warnings)
    hybrid.provenance = {}


def test_errors(calibration):
    with pytest.raises(DC2Error, match="before fit"):
        HybridEstimator().predict(calibration[0])
    with pytest.raises(DC2Error, match="at least one"):
        HybridEstimator(**SMALL).fit([])
    with pytest.raises(SweepError, match="tracked"):
        HybridEstimator(**SMALL).fit([calibration[0].with_(poses=None)])
    with pytest.raises(DC2Error, match="patch"):
        patch_grid(np.ones((20, 20), bool), (0.2, 0.2), n_depths=3, n_lateral=3, patch_mm=10)
    with pytest.raises(DC2Error, match="only 1 patches"):
        patch_grid(np.ones((20, 20), bool), (0.2, 0.2), n_depths=3, n_lateral=3, patch_mm=3)
    with pytest.raises(DC2Error, match="n_depths"):
        HybridEstimator(n_depths=0)
    with pytest.raises(DC2Error, match="missing"):
        HybridEstimator.from_dict({"kind": "hybrid"})


def test_patch_grid_stays_in_a_fan():
    from dc2core.training.synthetic import fan_mask

    fan = fan_mask(120, 160)
    g = patch_grid(fan, (0.3, 0.3), n_depths=4, n_lateral=3, patch_mm=3.0)
    ph, pw = g.size
    for r, c in g.top_left:
        assert fan[r:r + ph, c:c + pw].all()
    assert set(g.band) == {0, 1, 2, 3}


def test_curve_inverts_a_known_decorrelation():
    rng = np.random.default_rng(2)
    d = rng.uniform(0, 1.0, 4000)
    rho = 0.95 * np.exp(-d ** 2 / (2 * 0.4 ** 2)) + rng.normal(0, 0.02, d.size)
    c = DepthCurve.fit(rho, d)
    est, _ = c.distance(0.95 * np.exp(-np.array([0.2, 0.5]) ** 2 / (2 * 0.4 ** 2)))
    np.testing.assert_allclose(est, [0.2, 0.5], atol=0.05)
    assert c.sigma_mm == pytest.approx(0.4, rel=0.1)


def test_plane_prior_only_matters_without_data():
    x, y = np.meshgrid(np.linspace(0, 10, 4), np.linspace(0, 10, 4))
    x, y = x.ravel(), y.ravel()
    z = 0.2 + 0.01 * y
    coef, _ = fit_plane_map(z, x, y, np.full(z.size, 1e-6), [0, 0, 0], np.eye(3))
    np.testing.assert_allclose(coef, [0.2, 0.0, 0.01], atol=1e-4)
    coef, _ = fit_plane_map(z, x, y, np.full(z.size, 1e6), [0.1, 0, 0], np.eye(3) * 1e-6)
    np.testing.assert_allclose(coef, [0.1, 0, 0], atol=1e-3)


def test_turning_back_is_found_from_frames_around_the_turn(volume, hybrid):
    """The probe goes on, slows, turns back over 12 gaps and goes on again: frames on either side
    of a turn are close, which the speckle shows; without that cue every gap goes forwards."""
    t = np.arange(36)
    direction = 1 - 2 * 0.5 * (np.tanh((t - 12) / 1.5) - np.tanh((t - 24) / 1.5))
    p = np.zeros((36, 6))
    p[:, 2] = 0.2 * direction
    s = sweep_of(volume, p, start_z=-1.0).with_(poses=None)
    est = hybrid.predict(s)
    turns = est.details["turns"]
    assert len(turns) == 2 and abs(turns[0] - 12) <= 2 and abs(turns[1] - 24) <= 2, turns
    assert any("direction changes 2 time(s)" in w for w in est.warnings)
    assert np.mean(np.sign(est.params[:, 2]) == np.sign(p[:, 2])) > 0.85
    blind = HybridEstimator.from_dict({**hybrid.to_dict(), "detect_reversals": False}).predict(s)
    assert (blind.params[:, 2] > 0).all() and blind.details["turns"] == []
    true_end = p[:, 2].sum()
    assert abs(est.params[:, 2].sum() - true_end) < 0.3 * abs(blind.params[:, 2].sum() - true_end)


def test_correlation_floor_recovers_a_known_floor():
    """rho_k = A exp(-k^2 u) for frames k apart at a steady speed: the floor is A, whatever u."""
    a = np.array([0.95, 0.6, 0.3, 0.01])
    u = np.array([0.02, 0.3, 0.1, 0.05])
    g = 30
    rho1 = np.tile(a * np.exp(-u), (g, 1))
    rho2 = np.tile(a * np.exp(-4 * u), (g - 1, 1))
    rho1[5, 1] = rho2[7, 1] = np.nan  # a flat patch now and then is left out
    rho1[:, 2] = np.nan  # a patch that is never usable
    floor = correlation_floor(rho1, rho2)
    assert floor[:2] == pytest.approx(a[:2], rel=1e-9)
    assert floor[2] == 1.0
    assert floor[3] == pytest.approx(MIN_FLOOR)  # clipped: a patch of noise alone
    with pytest.raises(DC2Error, match="correlation_floor"):
        correlation_floor(rho1, rho2[:-1])


def test_noise_floor_keeps_a_noisy_sweep_at_its_speed(volume, calibration, hybrid):
    """Electronic noise the calibration sweeps did not have lowers every correlation: read as
    distance, the sweep looks faster than it went. The floor measured on the sweep removes that."""
    p = np.zeros((20, 6))
    p[:, 2] = 0.15
    s = sweep_of(volume, p)
    noisy = s.with_(frames=s.frames + np.random.default_rng(3).normal(0, 15, s.frames.shape).astype(np.float32),
                    poses=None)
    plain = HybridEstimator(**SMALL, noise_floor=False).fit(calibration)
    assert hybrid.noise_floor and not plain.noise_floor
    fast = plain.predict(noisy).params[:, 2].mean()
    est = hybrid.predict(noisy)
    assert fast > 1.5 * 0.15
    assert est.params[:, 2].mean() == pytest.approx(0.15, rel=0.25)
    floor = est.details["correlation_floor"]
    assert floor.shape == (len(patch_grid(np.ones(SHAPE, bool), SPACING, **SMALL).band),) and np.all(floor < 0.95)
    # on the clean sweep the floor stays near 1
    assert np.all(hybrid.predict(s.with_(poses=None)).details["correlation_floor"] > 0.9)


def test_models_without_the_noise_floor_key_load_without_it(hybrid):
    d = hybrid.to_dict()
    assert d["noise_floor"] is True and HybridEstimator.from_dict(d).noise_floor
    d.pop("noise_floor")
    assert not HybridEstimator.from_dict(d).noise_floor  # calibrated on raw correlations before the option
