"""The speckle-net estimator (registration in-plane + a learned per-patch elevational distance):
patch pairs, training on frames resampled from a fully developed speckle volume along known
motions, files, and the commands that write it (dc2 train-speckle, dc2 calibrate --base)."""
import json

import numpy as np
import pytest
from test_hybrid import SHAPE, SMALL, SPACING, gaps, sweep_of, volume  # noqa: F401  (volume: a fixture)

from dc2core.errors import DC2Error, FileFormatError
from dc2core.estimators import SpeckleNetEstimator, load_estimator
from dc2core.estimators.decorrelation import patch_grid
from dc2core.estimators.speckle_net import compensated_patch_pairs, patch_features
from dc2core.estimators.registration import params_to_warp
from dc2core.training.speckle import PatchSamples, calibrate_speckle, patch_samples, train_network, train_speckle

torch = pytest.importorskip("torch")
PX = 16


def test_patch_pairs_undo_the_in_plane_motion(volume):  # noqa: F811
    p = np.zeros((1, 6))
    p[0, 0], p[0, 5] = 0.6, 1.5  # 3 pixels across, 1.5 degrees in-plane, no elevation
    s = sweep_of(volume, p)
    grid = patch_grid(s.field, SPACING, **SMALL)
    right = params_to_warp(0.6, 0.0, 1.5, SPACING)
    x, rho = compensated_patch_pairs(s.frames[0], s.frames[1], right, grid, PX)
    _, rho_wrong = compensated_patch_pairs(s.frames[0], s.frames[1], np.eye(2, 3), grid, PX)
    assert x.shape == (len(grid.band), 2, PX, PX) and x.dtype == np.float32
    np.testing.assert_allclose(x.mean((2, 3)), 0, atol=1e-4)
    np.testing.assert_allclose(x.std((2, 3)), 1, atol=1e-3)
    assert rho.min() > 0.9 and rho_wrong.mean() < rho.mean() - 0.2
    flat = np.full(SHAPE, 7.0, np.float32)
    assert np.isnan(compensated_patch_pairs(flat, flat, right, grid, PX)[1]).all()
    f = patch_features(grid, SPACING, rho)
    assert f.shape == (len(grid.band), 5) and np.allclose(f[:, 4], rho)


def test_train_network_learns_distance_from_the_patches():
    """Pairs whose second patch is the first decorrelated by a known amount: the network's
    distance follows the target (r > 0.9 on held-out pairs) and its variance is finite."""
    rng = np.random.default_rng(0)

    def make(n):
        a = rng.normal(size=(n, 4, PX, PX))
        d = rng.uniform(0.0, 1.0, (n, 4))
        rho = np.exp(-d ** 2 / 0.5)[..., None, None]
        b = rho * a + np.sqrt(1 - rho ** 2) * rng.normal(size=a.shape)
        pairs = np.stack([a, b], 2)
        pairs = (pairs - pairs.mean((3, 4), keepdims=True)) / pairs.std((3, 4), keepdims=True)
        feats = np.zeros((n, 4, 5), np.float32)
        feats[..., 2:4] = 1.0
        return PatchSamples(pairs.astype(np.float16), feats, np.ones((n, 4), bool), d.astype(np.float32),
                            np.ones(n, int), np.zeros(n, int))

    est = SpeckleNetEstimator(patch_px=PX, width=16)
    hist = train_network(est, make(600), make(100), epochs=6, lr=3e-3, batch=32)["history"]
    assert hist[-1]["val_mae_mm"] < hist[0]["val_mae_mm"]
    test = make(200)
    d, v = est.distances(test.pairs.astype(np.float32), test.feats)
    assert np.corrcoef(d.ravel(), test.target.ravel())[0, 1] > 0.9
    assert np.isfinite(v).all() and (v > 0).all()


@pytest.fixture(scope="module")
def trained(volume):  # noqa: F811
    rng = np.random.default_rng(3)
    train = [sweep_of(volume, gaps(22, rng, tz=(0.05, 0.35), az=0.3)) for _ in range(3)]
    torch.manual_seed(0)
    est = SpeckleNetEstimator(patch_px=PX, width=16, **SMALL)
    est, summary = train_speckle(train, train[:1], epochs=20, lr=3e-3, max_starts=12, batch=8, est=est)
    return est, summary, train


def test_trained_estimator_follows_elevational_steps(volume, trained):  # noqa: F811
    est, summary, _ = trained
    assert summary["train_samples"] > 60 and est.sign == 1.0 and 0 < est.reach_mm < 5
    means = []
    for step in (0.1, 0.3):
        p = np.zeros((14, 6))
        p[:, 2] = step
        e = est.predict(sweep_of(volume, p).with_(poses=None))
        assert e.params.shape == (14, 6) and np.isfinite(e.std).all() and (e.std > 0).all()
        means.append(e.params[:, 2].mean())
    assert means[1] > 1.4 * means[0] > 0  # three times the motion gives clearly more
    assert 0.05 < means[0] < 0.2 and 0.15 < means[1] < 0.45


def test_files_round_trip_and_are_checked(volume, trained, tmp_path):  # noqa: F811
    est = trained[0]
    path = est.save(tmp_path / "m.json")
    d = json.loads(path.read_text())
    assert d["kind"] == "speckle-net" and d["weights"] == "m.safetensors" and len(d["weights_sha256"]) == 64
    back = load_estimator(path)
    assert isinstance(back, SpeckleNetEstimator) and back.describe()["patch_px"] == PX
    p = np.zeros((5, 6))
    p[:, 2] = 0.2
    s = sweep_of(volume, p).with_(poses=None)
    np.testing.assert_allclose(back.predict(s).params, est.predict(s).params, atol=1e-6)  # ONNX Runtime vs torch
    w = tmp_path / "m.safetensors"
    w.write_bytes(w.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(FileFormatError, match="SHA-256"):
        load_estimator(path)
    w.unlink()
    with pytest.raises(FileFormatError, match="network file is missing"):
        load_estimator(path)
    with pytest.raises(DC2Error, match="train-speckle"):
        SpeckleNetEstimator().fit([])


def test_calibration_fine_tunes_and_refits_on_the_users_sweeps(volume, trained):  # noqa: F811
    """Sweeps that all go backwards: calibration turns the sign and changes the network; the
    samples it trains on carry the tracked distances; the base is left as it was."""
    est = trained[0]
    rng = np.random.default_rng(9)
    back = []
    for _ in range(2):
        s = sweep_of(volume, gaps(16, rng, tz=(0.1, 0.25)), start_z=2.0)
        back.append(s.with_(frames=s.frames[::-1].copy(), poses=s.poses[::-1].copy()))
    x = patch_samples(back[0], est, max_starts=4)
    one = x.sep == 1
    assert x.target[one][x.mask[one]].mean() == pytest.approx(0.175, rel=0.3)
    before = {k: v.copy() for k, v in est.weights.items()}
    cal, summary = calibrate_speckle(est.copy(), back, epochs=2)
    assert cal.sign == -1.0 and summary["samples"] > 2 * 15
    assert any(not np.array_equal(before[k], cal.weights[k]) for k in before)
    assert all(np.array_equal(before[k], est.weights[k]) for k in before)
    p = np.zeros((6, 6))
    p[:, 2] = 0.2
    assert (cal.predict(sweep_of(volume, p).with_(poses=None)).params[:, 2] < 0).all()


def test_calibration_without_fine_tuning_reads_each_sweep_once(volume, trained, monkeypatch):  # noqa: F811
    """dc2 calibrate --epochs 0: the drift band and the depth scale share one measurement of every
    sweep, and give what two separate measurements give; a fine-tuned network cannot reuse them."""
    from dc2core.training.speckle import measure_unscaled, speckle_drift_band

    sweeps = trained[2]
    base = trained[0].copy()
    base.depth_scale = [0.5]  # a scale of its own is not what the calibration measures from
    band0 = speckle_drift_band(base, sweeps)
    cal0, sum0 = calibrate_speckle(base.copy(), sweeps)
    calls = []
    real = SpeckleNetEstimator.measure
    monkeypatch.setattr(SpeckleNetEstimator, "measure", lambda self, s, **kw: calls.append(1) or real(self, s, **kw))
    raw = measure_unscaled(base, sweeps)
    assert base.depth_scale == [0.5]  # restored
    band1 = speckle_drift_band(base, sweeps, raw=raw)
    cal1, sum1 = calibrate_speckle(base.copy(), sweeps, raw=raw)
    assert len(calls) == len(sweeps)
    np.testing.assert_allclose(sum1["depth_scale"], sum0["depth_scale"], rtol=1e-9)
    assert sum0["depth_scale"] != [0.5] and cal1.sign == cal0.sign
    np.testing.assert_allclose(cal1.prior_mean, cal0.prior_mean, rtol=1e-9)
    assert band1.to_dict() == band0.to_dict()
    with pytest.raises(ValueError, match="epochs > 0"):
        calibrate_speckle(base.copy(), sweeps, epochs=1, raw=raw)
    with pytest.raises(ValueError, match="2 measurements for 3 sweeps"):
        speckle_drift_band(base, sweeps, raw=raw[:2])


def test_depth_scale_is_the_ratio_of_tracked_to_measured_distance(volume, trained):  # noqa: F811
    """A network that measures half of every depth row's tracked distance (and a third of the
    deepest) gets the factors 2 and 3; patches beyond the reach do not count."""
    from dc2core.training.speckle import _depth_scale

    est = trained[0].copy()
    est.depth_scale = []
    s = trained[2][0]
    m = est.measure(s.with_(poses=None))
    g = m["grid"]
    rel = np.linalg.inv(s.poses[:-1]) @ s.poses[1:]
    pts = np.concatenate([g.centre_mm, np.zeros((len(g.band), 1)), np.ones((len(g.band), 1))], 1)
    z = np.abs(np.einsum("tj,pj->tp", rel[:, 2, :], pts))
    deepest = g.band == g.band.max()
    m["d"] = np.where(deepest[None, :], z / 3, z / 2)
    m["d"][0, :] = est.reach_mm + 1.0  # beyond the reach: ignored
    scale = _depth_scale(est, [s], [m])
    assert len(scale) == est.n_depths
    np.testing.assert_allclose([scale[k] for k in sorted(set(g.band))], [2.0] * (len(set(g.band)) - 1) + [3.0],
                               rtol=1e-9)
    est.depth_scale = scale
    d, v = est._scaled(np.ones((2, len(g.band))), np.ones((2, len(g.band))), g)
    np.testing.assert_allclose(d[0], np.where(deepest, 3.0, 2.0))
    np.testing.assert_allclose(v[0], np.where(deepest, 9.0, 4.0))


def test_a_turn_without_its_return_does_not_reverse_the_rest():
    """One strong turn and no evidence of the return: unconstrained, the rest of the sweep goes
    back; with the sweep ending forwards (the speckle-net's default) it returns after a short stretch."""
    from dc2core.estimators.decorrelation import reversal_signs

    on, back = np.zeros(20), np.zeros(20)
    back[8] = -30.0
    free = reversal_signs(on, back, penalty=10, back_cost=0.3)
    ends = reversal_signs(on, back, penalty=10, back_cost=0.3, end_back_cost=np.inf)
    assert free[-1] == -1 and (free[10:] == -1).all()
    assert ends[-1] == 1 and (ends == -1).sum() <= 4
    assert SpeckleNetEstimator().ends_forwards


def _pairs_of(signed, k_max=4, noise=0.0, seed=0, shortfall=1.0):
    """The (G-1, K, P) distances of frames c - k, c + k of per-gap signed elevations (G, P)."""
    rng = np.random.default_rng(seed)
    g, p = signed.shape
    dd = np.full((g - 1, k_max, p), np.nan)
    for c in range(1, g):
        for k in range(1, k_max + 1):
            if c - k < 0 or c + k > g:
                break
            dd[c - 1, k - 1] = shortfall * np.abs(signed[c - k:c + k].sum(0)) + noise * rng.standard_normal(p)
    return dd, np.full_like(dd, 0.01)


def test_the_sequence_turn_test_finds_turns_a_frame_or_two_apart():
    """A stretch back of 2 gaps and one of 20: the whole-sequence test finds all four turns, where
    the frame-by-frame test, allowing a turn only at a local maximum of its evidence, cannot find
    turns 2 frames apart; both start forwards."""
    from dc2core.estimators.decorrelation import reversal_signs, sequence_signs, turn_costs

    rng = np.random.default_rng(1)
    g = 100
    truth = np.ones(g)
    truth[30:50] = -1
    truth[70:72] = -1
    dist = 0.25 + 0.05 * rng.random((g, 12))
    dd, vv = _pairs_of(truth[:, None] * dist, noise=0.03)
    seq = sequence_signs(dist, dd, vv, max_mm=1.5, penalty=10, back_cost=0.3, end_back_cost=np.inf,
                         d_var=np.full_like(dist, 1e-4))
    np.testing.assert_array_equal(seq, truth)
    on, back = turn_costs(dist, dd, vv, max_mm=1.5)
    local = reversal_signs(on, back, penalty=10, back_cost=0.3, end_back_cost=np.inf)
    assert (local != truth).sum() >= 2  # the 2-gap stretch is beyond it
    assert seq[0] == local[0] == 1


def test_the_sequence_turn_test_allows_for_distances_that_do_not_quite_add_up():
    """Pair distances 20 % short of the sum of their gaps' (as the network's are where the motion
    is small) and no turn: with the sweep's own additivity ratio no gap is turned back; scored on
    the plain sum, gaps turned back one by one fit those short distances better."""
    from dc2core.estimators.decorrelation import sequence_signs

    rng = np.random.default_rng(2)
    dist = 0.08 + 0.04 * rng.random((80, 12))  # slow: every k = 1 .. 4 within the reach
    dd, vv = _pairs_of(dist, shortfall=0.8)
    kw = dict(max_mm=1.5, penalty=10, back_cost=0.3, end_back_cost=np.inf)
    assert (sequence_signs(dist, dd, vv, **kw) == 1).all()
    assert (sequence_signs(dist, dd, vv, additivity=False, **kw) == -1).any()


def test_a_sweep_that_truly_ends_going_back_keeps_its_last_stretch():
    """40 gaps back at the end, clearly measured: with ending backwards costing 3 turns (the
    speckle-net's END_TURNS) the sequence test keeps it; made a rule (an infinite cost), the
    stretch must be turned round somewhere and gaps go the wrong way."""
    from dc2core.estimators.decorrelation import sequence_signs
    from dc2core.estimators.speckle_net import END_TURNS

    rng = np.random.default_rng(3)
    truth = np.ones(100)
    truth[60:] = -1
    dist = 0.25 + 0.05 * rng.random((100, 12))
    dd, vv = _pairs_of(truth[:, None] * dist, noise=0.03)
    kw = dict(max_mm=1.5, penalty=10, back_cost=0.3, d_var=np.full_like(dist, 1e-4))
    np.testing.assert_array_equal(sequence_signs(dist, dd, vv, end_back_cost=END_TURNS * 10, **kw), truth)
    assert (sequence_signs(dist, dd, vv, end_back_cost=np.inf, **kw) != truth).any()


def test_speckle_net_turn_model_is_stored_and_older_files_keep_the_local_test(tmp_path):
    """New models and the bundled one use the sequence test; a file without the key (written
    before it) loads with the local one; an unknown name is refused."""
    bundled = load_estimator("dc2core/weights/speckle_net.json")
    assert bundled.turn_model == "sequence" and SpeckleNetEstimator().turn_model == "sequence"
    assert bundled.describe()["turn_model"] == "sequence"  # report.json records which test ran
    d = json.loads(open("dc2core/weights/speckle_net.json").read())
    assert d["turn_model"] == "sequence"
    old = {k: v for k, v in d.items() if k != "turn_model"}
    (tmp_path / "old.json").write_text(json.dumps(old))
    import shutil

    shutil.copy("dc2core/weights/speckle_net.safetensors", tmp_path / d["weights"])
    assert load_estimator(tmp_path / "old.json").turn_model == "local"
    with pytest.raises(DC2Error, match="turn_model"):
        SpeckleNetEstimator(turn_model="global")


def test_onnx_export_runs_the_same_network_without_torch(volume, trained, tmp_path, monkeypatch):  # noqa: F811
    """save() writes MODEL.onnx beside the weights; a loaded model runs it (backend onnxruntime) and
    gives torch's motion; without the export, or with DC2_BACKEND=torch, torch runs, the same."""
    path = trained[0].save(tmp_path / "m.json")
    assert (tmp_path / "m.onnx").is_file()
    p = np.zeros((6, 6))
    p[:, 2] = 0.2
    s = sweep_of(volume, p).with_(poses=None)
    ort = load_estimator(path)
    a = ort.predict(s).params
    assert ort.describe()["backend"] == "onnxruntime"
    monkeypatch.setenv("DC2_BACKEND", "torch")
    forced = load_estimator(path)
    np.testing.assert_allclose(forced.predict(s).params, a, atol=1e-5)
    assert forced.describe()["backend"] == "torch"
    monkeypatch.delenv("DC2_BACKEND")
    (tmp_path / "m.onnx").unlink()
    plain = load_estimator(path)
    np.testing.assert_allclose(plain.predict(s).params, a, atol=1e-5)
    assert plain.describe()["backend"] == "torch" and "no ONNX export" in plain.describe()["backend_note"]


def test_bundled_speckle_net_and_its_export_agree():
    """The shipped model loads, its export is of its weights (a retrained file without a new
    export fails here: `make weights-speckle` writes both), and both give the same distances."""
    from dc2core.estimators.speckle_net import N_FEATURES

    est = load_estimator("dc2core/weights/speckle_net.json")
    assert est.describe()["backend"] == "onnxruntime", est.describe()["backend_note"]
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 12, 2, est.patch_px, est.patch_px)).astype(np.float32)
    f = rng.uniform(0, 1, (5, 12, N_FEATURES)).astype(np.float32)
    d_o, v_o = est.distances(x, f)
    est._session = False  # torch from here on
    d_t, v_t = est.distances(x, f)
    np.testing.assert_allclose(d_o, d_t, atol=1e-5)
    np.testing.assert_allclose(np.log(v_o), np.log(v_t), atol=1e-4)


def test_a_failed_save_leaves_nothing(trained, tmp_path, monkeypatch):
    est = trained[0].copy()

    def broken(*a, **k):
        raise RuntimeError("export failed")

    monkeypatch.setattr(SpeckleNetEstimator, "export_onnx", broken)
    with pytest.raises(RuntimeError, match="export failed"):
        est.save(tmp_path / "m.json")
    assert list(tmp_path.iterdir()) == []


def test_the_drift_band_of_a_fine_tuned_calibration_comes_from_fine_tuned_folds(trained):  # noqa: F811
    """dc2 calibrate --epochs N: each sweep of the band is estimated by the whole calibration,
    fine-tuning included, run on the other sweeps; the base is left as it was."""
    from dc2core.estimators.classical import training_params
    from dc2core.training.speckle import band_folds, speckle_drift_band
    from dc2core.uncertainty import fit_drift_model

    assert band_folds(3) == [[0], [1], [2]]
    assert band_folds(10) == [[0, 4, 8], [1, 5, 9], [2, 6], [3, 7]]
    sweeps = trained[2]
    base = trained[0]
    before = {k: v.copy() for k, v in base.weights.items()}
    band = speckle_drift_band(base, sweeps, epochs=1, seed=3)
    assert all(np.array_equal(before[k], base.weights[k]) for k in before)
    assert "1 epochs of fine-tuning" in band.calibrated_on and band.n_sweeps == 3
    cases = []
    for i, s in enumerate(sweeps):
        cal, _ = calibrate_speckle(base.copy(), [sweeps[j] for j in range(3) if j != i], epochs=1, seed=3)
        cases.append((training_params(s), cal.predict(s.with_(poses=None)).params, s.shape, s.spacing))
    expected = fit_drift_model(cases, calibrated_on=band.calibrated_on)
    assert band.to_dict() == expected.to_dict()
    assert band.to_dict() != speckle_drift_band(base, sweeps).to_dict()  # the unrefined folds differ
    with pytest.raises(ValueError, match="epochs > 0"):
        speckle_drift_band(base, sweeps, epochs=1, raw=[None] * 3)
