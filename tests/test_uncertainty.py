"""The drift band (dc2core/uncertainty.py), segmentation confidence and the trust verdict, on
synthetic estimates whose true error is drawn from a known model."""
import json
import math

import numpy as np
import pytest

from dc2core.errors import DC2Error, FileFormatError
from dc2core.segmentation.confidence import segmentation_confidence
from dc2core.trust import verdict
from dc2core.uncertainty import (DriftModel, _final_centre_drift, _fit_bias, conformal_quantile, effective_dimension,
                                 find_drift_model, fit_drift_model, propagate, uninformed_band_ratio)

SHAPE, SPACING = (60, 80), (0.3, 0.3)
TRUE_BIAS = np.array([0.02, 0.02, 0.05, 0.1, 0.05, 0.05])
TRUE_NOISE = np.array([0.03, 0.03, 0.05, 0.1, 0.1, 0.05])


def _cases(n, seed, gaps=60):
    """Sweeps whose estimate errs by a sweep-wide bias + per-gap noise of known sizes."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        true = np.tile([0.0, 0.0, 0.4, 0.0, 0.0, 0.0], (gaps, 1)) + rng.normal(scale=0.02, size=(gaps, 6))
        est = true + rng.normal(size=6) * TRUE_BIAS + rng.normal(size=(gaps, 6)) * TRUE_NOISE
        out.append((true, est, SHAPE, SPACING))
    return out


def test_fit_recovers_the_error_model_and_covers_new_sweeps():
    """Calibrated on 80 sweeps, the band covers new sweeps of the same kind about 90 % of the time.

    The bounds are wide for a unit test on purpose: the 90 % quantile of 80 drifts has a sampling
    error of about 10 %, i.e. about +-5 points of coverage; the benchmark (docs/uncertainty.md)
    measures the real figure on the bundled model.
    """
    model = fit_drift_model(_cases(80, seed=1), calibrated_on="synthetic", n_samples=200)
    np.testing.assert_allclose(model.noise_std, TRUE_NOISE, rtol=0.1)
    # every sweep moves alike here: only the sum of the additive and relative parts is identified
    per_sweep = np.array([model.sweep_bias_std(e) for _, e, _, _ in _cases(80, seed=1)])
    np.testing.assert_allclose(np.sqrt((per_sweep ** 2).mean(axis=0)), TRUE_BIAS, rtol=0.35)
    additive = fit_drift_model(_cases(80, seed=1), n_samples=200, relative=False)
    np.testing.assert_allclose(additive.bias_std, TRUE_BIAS, rtol=0.35)
    assert additive.scale_std == (0.0,) * 6
    assert 0.88 <= model.coverage_on_calibration <= 0.92 and model.n_sweeps == 80
    test = _cases(150, seed=2)
    bands = [propagate(e, model, frame_shape=s, spacing=sp, n_samples=200).final_drift_mm_p90 for _, e, s, sp in test]
    drifts = [_final_centre_drift(t, e, s, sp) for t, e, s, sp in test]
    coverage = np.mean(np.array(drifts) <= np.array(bands))
    assert 0.8 <= coverage <= 0.99
    # Informative, not huge: for a drift that is one Gaussian component in magnitude (half-normal)
    # even a perfect 90 % band is 2.06x the mean drift; 2.5x allows the calibration's error.
    assert np.mean(bands) <= 2.5 * np.mean(drifts)
    # A band that ignored the sweep-wide bias (noise only) would be far too narrow.
    narrow = DriftModel(bias_std=np.zeros(6), noise_std=model.noise_std)
    nb = [propagate(e, narrow, frame_shape=s, spacing=sp, n_samples=200).final_drift_mm_p90 for _, e, s, sp in test]
    assert np.mean(np.array(drifts) <= np.array(nb)) < 0.6


SCALE = np.array([0.0, 0.0, 0.15, 0.15, 0.0, 0.0])  # the true per-sweep scale error (tz, ax)
ADD, NOISE = np.full(6, 0.003), np.array([0.01, 0.01, 0.03, 0.03, 0.01, 0.01])


def _scaled_cases(n, seed):
    """Sweeps of 40-100 gaps and of various speeds whose estimate errs mostly by a per-sweep
    scale error of the elevational speed and the tilt: est = true (1 + s) + a + e_t."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        g, v, w = rng.integers(40, 101), rng.uniform(0.05, 0.5), rng.uniform(0.02, 0.3)
        true = np.tile([0.0, 0.0, v, w, 0.0, 0.0], (g, 1)) + rng.normal(scale=0.01, size=(g, 6))
        est = true * (1 + rng.normal(size=6) * SCALE) + rng.normal(size=6) * ADD + rng.normal(size=(g, 6)) * NOISE
        out.append((true, est, SHAPE, SPACING))
    return out


def test_a_scale_error_is_fitted_as_one_and_narrows_the_band_of_slow_sweeps():
    """On a population whose drift grows with how far each sweep moved, the relative model
    recovers the scale error and, at the same coverage, gives slow sweeps a narrower band than
    the additive model (which makes the drift grow with the frame count instead)."""
    cal, test = _scaled_cases(60, seed=11), _scaled_cases(120, seed=12)
    rel = fit_drift_model(cal, n_samples=200, tempering=0.0)
    np.testing.assert_allclose(np.asarray(rel.scale_std)[[2, 3]], SCALE[[2, 3]], rtol=0.25)
    additive = fit_drift_model(cal, n_samples=200, relative=False, tempering=0.0)
    drift = np.array([_final_centre_drift(*c) for c in test])
    moved = np.array([np.abs(e[:, 2]).sum() for _, e, _, _ in test])
    slow = moved <= np.quantile(moved, 1 / 3)
    bands = {}
    for name, m in (("relative", rel), ("additive", additive)):
        b = np.array([propagate(e, m, frame_shape=s, spacing=sp, n_samples=200).final_drift_mm_p90
                      for _, e, s, sp in test])
        assert 0.8 <= np.mean(drift <= b) <= 0.98, name
        bands[name] = b
    assert np.mean(drift[slow] <= bands["relative"][slow]) >= 0.75
    assert bands["relative"][slow].mean() < 0.75 * bands["additive"][slow].mean()


def test_fit_bias_recovers_additive_and_relative_parts():
    rng = np.random.default_rng(13)
    motion = rng.uniform(-1, 1, size=(2000, 6)) * [0, 1, 1, 1, 1, 1]  # tx: no motion at all
    a, r = np.array([0.02, 0.0, 0.05, 0.01, 0.03, 0.0]), np.array([0.0, 0.2, 0.0, 0.1, 0.05, 0.0])
    means = rng.normal(size=(2000, 6)) * np.sqrt(a ** 2 + r ** 2 * motion ** 2)
    add, rel = _fit_bias(means, motion)
    np.testing.assert_allclose(add, a, atol=0.004)
    assert rel[0] == 0  # no motion: nothing to be relative to
    for u in (0.5, 1.0):  # the modelled std of a sweep's mean error, at two speeds
        np.testing.assert_allclose(np.hypot(add, rel * u)[1:], np.hypot(a, r * u)[1:], rtol=0.06)


def test_tempering_scales_the_band_by_the_square_root_of_the_models_p90():
    m = DriftModel(bias_std=TRUE_BIAS, noise_std=TRUE_NOISE, conformal_factor=0.8, tempering=0.5, reference_p90_mm=4.0)
    assert m.band_factor(4.0) == 0.8 and m.band_factor(16.0) == pytest.approx(0.4)
    params = _cases(1, seed=4)[0][1]
    plain = propagate(params, DriftModel(bias_std=TRUE_BIAS, noise_std=TRUE_NOISE), frame_shape=SHAPE, spacing=SPACING)
    tempered = propagate(params, m, frame_shape=SHAPE, spacing=SPACING)
    r = plain.final_drift_mm_p90  # the model's p90 (q = 1, untempered)
    assert tempered.final_drift_mm_p90 == pytest.approx(0.8 * np.sqrt(4.0 * r))
    np.testing.assert_allclose(tempered.centre_p90_mm, plain.centre_p90_mm * 0.8 * np.sqrt(4.0 / r))
    # tempering 1: one band for every sweep, q r_ref
    flat = fit_drift_model(_cases(20, seed=14), n_samples=100, tempering=1.0)
    bands = [propagate(e, flat, frame_shape=SHAPE, spacing=SPACING, n_samples=100).final_drift_mm_p90
             for _, e, _, _ in _cases(3, seed=15)]
    np.testing.assert_allclose(bands, flat.conformal_factor * flat.reference_p90_mm)


def test_a_band_file_written_before_the_relative_part_loads_and_behaves_as_before(tmp_path):
    """A file without scale_std / tempering / reference_p90_mm: the additive model and the plain
    conformal scale, to the last digit (4.805964849473962 mm is what the code before gave)."""
    old = {"kind": "drift-model", "bias_std": TRUE_BIAS.tolist(), "noise_std": TRUE_NOISE.tolist(),
           "conformal_factor": 0.8, "n_sweeps": 20, "calibrated_on": "old", "coverage_on_calibration": 0.9, "extra": {}}
    (tmp_path / "old.uncertainty.json").write_text(json.dumps(old))
    m = DriftModel.load(tmp_path / "old.uncertainty.json")
    assert m.scale_std == (0.0,) * 6 and m.tempering == 0 and m.reference_p90_mm == 0
    u = propagate(_cases(1, seed=4)[0][1], m, frame_shape=SHAPE, spacing=SPACING)
    assert u.final_drift_mm_p90 == pytest.approx(4.805964849473962, rel=1e-12)


def test_a_perfect_estimator_gets_a_narrow_band():
    cases = [(t, t.copy(), s, sp) for t, _, s, sp in _cases(5, seed=3)]
    model = fit_drift_model(cases)
    u = propagate(cases[0][1], model, frame_shape=SHAPE, spacing=SPACING)
    assert u.final_drift_mm_p90 < 1e-6 and np.allclose(u.centre_std_mm, 0)


def test_propagation_shapes_and_growth():
    model = DriftModel(bias_std=TRUE_BIAS, noise_std=TRUE_NOISE)
    params = _cases(1, seed=4)[0][1]
    u = propagate(params, model, frame_shape=SHAPE, spacing=SPACING)
    assert u.centre_std_mm.shape == (61,) and u.corner_std_mm.shape == (61,)
    assert u.centre_std_mm[0] == 0 and np.all(np.diff(u.centre_std_mm[::10]) > 0)  # spreads along the sweep
    lo, hi = u.sweep_length_mm_interval
    assert lo < 60 * 0.4 < hi and u.length_ratio_interval[0] < 1 < u.length_ratio_interval[1]
    again = propagate(params, model, frame_shape=SHAPE, spacing=SPACING)
    assert again.final_drift_mm_p90 == u.final_drift_mm_p90  # seeded


def test_drift_model_file_round_trip_and_errors(tmp_path):
    m = fit_drift_model(_cases(10, seed=5), calibrated_on="x")
    back = DriftModel.load(m.save(tmp_path / "u.json"))
    assert back == m
    (tmp_path / "bad.json").write_text(json.dumps({"kind": "drift-model", "bias_std": [1, 2], "noise_std": [0] * 6}))
    with pytest.raises(FileFormatError, match="bias_std"):
        DriftModel.load(tmp_path / "bad.json")
    for key, value, match in (("scale_std", [-0.1] * 6, "scale_std"), ("tempering", 1.5, "tempering"),
                              ("reference_p90_mm", 0.0, "reference_p90_mm")):
        d = {**m.to_dict(), key: value}
        (tmp_path / "bad.json").write_text(json.dumps(d))
        with pytest.raises(FileFormatError, match=match):
            DriftModel.load(tmp_path / "bad.json")
    with pytest.raises(DC2Error, match="at least 3"):
        fit_drift_model(_cases(2, seed=6))


def test_estimator_files_carry_their_band(tmp_path):
    from dc2core.estimators import LinearMotion, load_estimator

    m = fit_drift_model(_cases(10, seed=7))
    path = LinearMotion(np.zeros(6)).save(tmp_path / "lin.json")
    assert find_drift_model(load_estimator(path)) is None
    d = json.loads(path.read_text())
    d["uncertainty"] = m.to_dict()
    path.write_text(json.dumps(d))
    assert find_drift_model(load_estimator(path)) == m


def test_a_band_knows_the_pixel_size_it_was_calibrated_on():
    m = fit_drift_model(_cases(10, seed=8))
    assert m.extra["pixel_spacing_mm_range"] == [0.3, 0.3]
    assert m.geometry_warning((0.3, 0.3)) is None and m.geometry_warning((0.36, 0.36)) is None
    assert "calibrated on sweeps of 0.3-0.3 mm pixels, this sweep's are 0.2 mm" in m.geometry_warning((0.2, 0.2))
    assert m.geometry_warning((0.3, 0.4)) is not None
    old = DriftModel(bias_std=np.zeros(6), noise_std=np.ones(6))  # a file from before: nothing to compare
    assert old.geometry_warning((5.0, 5.0)) is None
    again = DriftModel.from_dict(m.to_dict())
    assert again.geometry_warning((0.2, 0.2)) == m.geometry_warning((0.2, 0.2))


def test_the_bundled_model_ships_a_calibrated_band():
    from dc2core.estimators import load_estimator

    m = find_drift_model(load_estimator(None))
    assert m is not None and m.n_sweeps >= 10 and m.coverage_on_calibration >= 0.85


def test_segmentation_confidence_sure_and_hesitant():
    t, h, w = 10, 40, 40
    yy, xx = np.mgrid[:h, :w]
    disc = ((yy - 20) ** 2 + (xx - 20) ** 2 < 100).astype(np.float32)
    sure = np.stack([disc * 0.98 + 0.01 if 2 <= k <= 7 else np.full((h, w), 0.01, np.float32) for k in range(t)])
    c = segmentation_confidence(sure)
    assert c["margin"] > 0.9 and c["frames_with_gland_fraction"] == 0.6 and c["gland_runs"] == 1
    assert c["margin_per_frame"][0] is None and c["margin_per_frame"][3] > 0.9
    hesitant = np.full((t, h, w), 0.45, np.float32)
    hesitant[::3] = disc * 0.15 + 0.45  # p = 0.6 inside: a margin of 0.2
    c = segmentation_confidence(hesitant)
    assert c["margin"] < 0.3 and c["gland_runs"] == 4
    nothing = segmentation_confidence(np.zeros((t, h, w), np.float32))
    assert nothing["margin"] is None and nothing["frames_with_gland_fraction"] == 0


@pytest.mark.parametrize("report, reasons", [
    ({"trajectory": "tracked", "prostate_volume_cc": 30.0, "warnings": []}, []),
    ({"trajectory": "estimated", "uncertainty": None, "warnings": []}, ["no calibrated drift band"]),
    ({"trajectory": "estimated", "uncertainty": {"final_drift_mm_p90": 12.0}, "sweep_length_mm": 60.0,
      "warnings": []}, ["wide drift band"]),
    ({"trajectory": "estimated", "uncertainty": {"final_drift_mm_p90": 3.0}, "sweep_length_mm": 60.0,
      "warnings": ["pixel spacing [0.5] mm is outside the training range [0.1, 0.3] mm: ..."]}, ["training ranges"]),
    ({"trajectory": "estimated", "uncertainty": {"final_drift_mm_p90": 3.0, "geometry_note": "drift band "
      "calibrated on sweeps of 0.29-0.49 mm pixels, this sweep's are 0.2 mm: the band may not hold"},
      "sweep_length_mm": 60.0, "warnings": []}, ["the band may not hold"]),
    ({"trajectory": "estimated", "uncertainty": {"final_drift_mm_p90": 3.0}, "sweep_length_mm": 60.0,
      "warnings": ["the sweep angle 40 deg (--sweep-angle) scales the estimated tilt by 1.85 (the images gave "
                   "21.6 deg): check the angle, or the sweep is not a tilt about the lateral axis"]},
     ["the given sweep angle and the images disagree"]),
    ({"trajectory": "tracked", "prostate_volume_cc": 7293.0}, ["implausible prostate volume"]),
    ({"trajectory": "tracked", "segmentation": {"confidence": {"margin": 0.3, "frames_with_gland_fraction": 0.5}}},
     ["low segmentation confidence"]),
    ({"trajectory": "tracked", "segmentation": {"confidence": {"margin": None, "frames_with_gland_fraction": 0.0}}},
     ["found a gland in only 0 %"]),
])
def test_trust_verdict(report, reasons):
    v = verdict(report)
    assert v["verdict"] == ("doubtful" if reasons else "ok")
    assert len(v["reasons"]) == len(reasons) and all(r in got for r, got in zip(reasons, v["reasons"]))


def test_the_conformal_factor_covers_90_percent_in_expectation():
    """Over many calibration draws, a new score falls below the factor read at rank 0.9 (n + 1) in
    90 % of cases, from 9 scores as from 30; the plain 90 % quantile, the rule it replaced, covers
    82 % from 9 (and about 75 % from 4). Fewer than 9 scores cannot give a 90 % rank."""
    rng = np.random.default_rng(5)
    for n, plain_expected in ((9, 0.82), (30, 0.874)):
        cal = np.exp(rng.normal(0.0, 0.6, size=(4000, n)))
        new = np.exp(rng.normal(0.0, 0.6, size=4000))
        got = np.mean([x <= conformal_quantile(c) for c, x in zip(cal, new)])
        plain = np.mean([x <= np.quantile(c, 0.9) for c, x in zip(cal, new)])
        assert got == pytest.approx(0.9, abs=0.015), (n, got)
        assert plain == pytest.approx(plain_expected, abs=0.02), (n, plain)
    cal = np.exp(rng.normal(0.0, 0.6, size=(4000, 4)))
    new = np.exp(rng.normal(0.0, 0.6, size=4000))
    assert 0.72 < np.mean([x <= np.quantile(c, 0.9) for c, x in zip(cal, new)]) < 0.8
    assert conformal_quantile(np.arange(1.0, 20.0)) == pytest.approx(18.0)  # rank 0.9 * 20
    assert conformal_quantile(np.arange(1.0, 31.0)) == pytest.approx(27.9)
    assert conformal_quantile([5.0, 1.0, 3.0, 2.0, 4.0, 6.0, 7.0, 8.0, 9.0]) == pytest.approx(9.0)
    with pytest.raises(DC2Error, match="at least 9 scores, got 8"):
        conformal_quantile(np.ones(8))
    for bad in ([1.0] * 8 + [np.nan], [1.0] * 8 + [-0.5]):
        with pytest.raises(DC2Error, match="finite and >= 0"):
            conformal_quantile(bad)
    with pytest.raises(DC2Error, match="coverage"):
        conformal_quantile(np.ones(20), coverage=1.0)


def test_below_9_sweeps_the_band_is_the_fitted_models_own_p90():
    """With too few sweeps for a 90 % rank the band is the error model's p90 (q = 1, untempered);
    from 9 on, the conformal factor and the tempering."""
    few = fit_drift_model(_cases(5, seed=2), n_samples=200)
    assert few.conformal_factor == 1.0 and few.tempering == 0.0 and few.reference_p90_mm == 0.0
    true, est, s, sp = _cases(1, seed=3)[0]
    base = DriftModel(bias_std=few.bias_std, noise_std=few.noise_std, scale_std=few.scale_std)
    assert propagate(est, few, frame_shape=s, spacing=sp).final_drift_mm_p90 == pytest.approx(
        propagate(est, base, frame_shape=s, spacing=sp).final_drift_mm_p90)
    many = fit_drift_model(_cases(9, seed=2), n_samples=200)
    assert many.tempering == 0.5 and many.conformal_factor != 1.0


@pytest.mark.parametrize("n, dims", [(4, 1), (10, 1), (4, 3)])
def test_the_uninformed_band_ratio_is_what_a_gaussian_predictive_bound_reaches(n, dims):
    """Drawn calibration sets of n Gaussian drift vectors in ``dims`` dimensions: the band
    r sqrt(F) covers 90 % of new drifts, and its mean over the mean true drift is the formula."""
    from scipy import stats

    rng = np.random.default_rng(11)
    cal = rng.normal(size=(20000, n, dims))
    new = np.linalg.norm(rng.normal(size=(20000, dims)), axis=1)
    band = np.sqrt((cal ** 2).sum(axis=2).mean(axis=1) * stats.f.ppf(0.9, dims, n * dims))
    assert np.mean(new <= band) == pytest.approx(0.9, abs=0.01)
    assert band.mean() / new.mean() == pytest.approx(uninformed_band_ratio(n, dims), rel=0.02)


def test_uninformed_band_ratio_limits_and_effective_dimension():
    """Known spread: the p90 over the mean of |N(0, 1)| (2.06) and of a 3-D Maxwell (1.57); the
    participation ratio of drifts along a line is 1, of isotropic ones 3; bad input is refused."""
    assert uninformed_band_ratio(math.inf, 1) == pytest.approx(1.6449 / 0.79788, rel=1e-3)
    assert uninformed_band_ratio(math.inf, 3) == pytest.approx(2.5003 / 1.5958, rel=1e-3)
    assert uninformed_band_ratio(4, 1) > uninformed_band_ratio(10, 1) > uninformed_band_ratio(30, 1) > 2.06
    rng = np.random.default_rng(3)
    line = rng.normal(size=(50, 1)) * np.array([[0.6, 0.0, 0.8]])
    assert effective_dimension(line) == pytest.approx(1.0)
    assert effective_dimension(rng.normal(size=(20000, 3))) == pytest.approx(3.0, abs=0.02)
    with pytest.raises(DC2Error, match="finite"):
        effective_dimension([[np.nan, 1.0, 0.0]])
    with pytest.raises(DC2Error, match="dims > 0"):
        uninformed_band_ratio(4, 0)


def test_a_band_file_holds_one_band_per_frame_geometry(tmp_path):
    """Bands fitted on coarse and on fine pixels, merged into one file: a sweep gets the band of
    its pixel size, the nearest one outside both (with its warning), and an install at a geometry
    already there replaces that band only."""
    from dc2core.uncertainty import load_drift_models, merge_bands, save_drift_models, select_band

    def band(lo, hi, q):
        return DriftModel(bias_std=[0.1] * 6, noise_std=[0.1] * 6, conformal_factor=q,
                          extra={"pixel_spacing_mm_range": [lo, hi]})

    fine, coarse = band(0.15, 0.25, 1.0), band(0.3, 0.5, 0.7)
    bands = merge_bands(merge_bands([], coarse), fine)
    assert [b.conformal_factor for b in bands] == [1.0, 0.7]  # ordered by pixel size
    path = save_drift_models(bands, tmp_path / "m.uncertainty.json")
    assert json.loads(path.read_text())["kind"] == "drift-models"
    back = load_drift_models(path)
    assert select_band(back, (0.2, 0.2)).conformal_factor == 1.0 and select_band(back, (0.45, 0.45)).conformal_factor == 0.7
    assert select_band(back, (0.27, 0.27)).conformal_factor == 1.0  # nearer the fine range
    assert select_band(back, None).conformal_factor == 1.0
    far = select_band(back, (1.0, 1.0))
    assert far.conformal_factor == 0.7 and far.geometry_warning((1.0, 1.0)) is not None
    again = merge_bands(back, band(0.32, 0.48, 0.8))
    assert [b.conformal_factor for b in again] == [1.0, 0.8]
    assert merge_bands(back, DriftModel(bias_std=[0.1] * 6, noise_std=[0.1] * 6)) != back  # no range: replaces all
    save_drift_models([coarse], tmp_path / "one.json")
    assert json.loads((tmp_path / "one.json").read_text())["kind"] == "drift-model"  # one band: the old format
    (tmp_path / "bad.json").write_text(json.dumps({"kind": "drift-models", "bands": []}))
    with pytest.raises(FileFormatError, match="bad.json"):
        load_drift_models(tmp_path / "bad.json")


def test_the_default_estimator_ships_bands_for_both_frame_sizes():
    from dc2core.estimators import load_estimator

    est = load_estimator(None)
    small, large = find_drift_model(est, spacing=(0.4, 0.4)), find_drift_model(est, spacing=(0.2, 0.2))
    assert small is not large and "--height 240" in small.calibrated_on and "--height 480" in large.calibrated_on
    assert small.geometry_warning((0.4, 0.4)) is None and large.geometry_warning((0.2, 0.2)) is None


def _tilt_cases(n, seed, gaps=60):
    """Tilting sweeps whose estimate gets the tilt's total wrong by a per-sweep scale."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        true = np.tile([0.0, 0.0, 0.2, 0.5, 0.0, 0.0], (gaps, 1)) + rng.normal(scale=0.02, size=(gaps, 6))
        est = true + rng.normal(size=(gaps, 6)) * TRUE_NOISE
        est[:, 3] *= np.exp(rng.normal(0, 0.25))  # the tilt total the images misjudge
        out.append((true, est, SHAPE, SPACING))
    return out


def test_a_band_for_sweeps_whose_angle_is_given(tmp_path):
    """With the angle given the tilt's scale error is gone: the band fitted so is narrower, is
    given only to such sweeps, and lives in the same file beside the ordinary bands."""
    from dc2core.geometry import total_angle_deg
    from dc2core.uncertainty import (angle_given, fit_known_angle_model, known_angle_cases, load_drift_models,
                                     merge_bands, save_drift_models, select_band)

    cal = _tilt_cases(40, seed=11)
    exact = known_angle_cases(cal, 0.0)
    for (t, _, _, _), (_, e, _, _) in zip(cal, exact):
        assert total_angle_deg(e) == pytest.approx(total_angle_deg(t), abs=1e-3)
    ordinary = fit_drift_model(cal, n_samples=200)
    given = fit_known_angle_model(cal, 1.0, n_samples=200)
    assert angle_given(given) and not angle_given(ordinary) and given.extra["angle_error_std_deg"] == 1.0
    test = _tilt_cases(40, seed=12)
    wide = np.mean([propagate(e, ordinary, frame_shape=SHAPE, spacing=SPACING).final_drift_mm_p90 for _, e, _, _ in test])
    scaled = known_angle_cases(test, 1.0, seed=3)
    p90 = np.array([propagate(e, given, frame_shape=SHAPE, spacing=SPACING).final_drift_mm_p90 for _, e, _, _ in scaled])
    drift = np.array([_final_centre_drift(*c) for c in scaled])
    assert p90.mean() < 0.7 * wide and 0.75 <= (drift <= p90).mean() <= 1.0
    bands = merge_bands(merge_bands([], ordinary), given)
    assert [angle_given(b) for b in bands] == [False, True]
    assert [angle_given(b) for b in merge_bands(bands, fit_drift_model(cal[:20]))] == [False, True]  # replaced its kind
    save_drift_models(bands, tmp_path / "m.uncertainty.json")
    back = load_drift_models(tmp_path / "m.uncertainty.json")
    assert not angle_given(select_band(back, SPACING)) and angle_given(select_band(back, SPACING, sweep_angle_given=True))
    assert select_band([ordinary], SPACING, sweep_angle_given=True) is None  # none of that kind


def test_the_bundled_default_has_a_band_for_a_given_angle_at_its_training_size():
    from dc2core.estimators import load_estimator
    from dc2core.uncertainty import angle_given

    est = load_estimator(None)
    given = find_drift_model(est, spacing=(0.4, 0.4), sweep_angle_given=True)
    assert angle_given(given) and given.n_sweeps >= 30 and given.geometry_warning((0.4, 0.4)) is None
    assert not angle_given(find_drift_model(est, spacing=(0.4, 0.4)))
    # at 480 x 640 pixels no band for a given angle was calibrated: the ordinary band of that size
    fine = find_drift_model(est, spacing=(0.2, 0.2), sweep_angle_given=True)
    assert not angle_given(fine) and fine.geometry_warning((0.2, 0.2)) is None
