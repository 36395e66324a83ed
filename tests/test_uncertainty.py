"""The drift band (dc2core/uncertainty.py), segmentation confidence and the trust verdict, on
synthetic estimates whose true error is drawn from a known model."""
import json

import numpy as np
import pytest

from dc2core.errors import DC2Error, FileFormatError
from dc2core.segmentation.confidence import segmentation_confidence
from dc2core.trust import verdict
from dc2core.uncertainty import DriftModel, _final_centre_drift, find_drift_model, fit_drift_model, propagate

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
    np.testing.assert_allclose(model.bias_std, TRUE_BIAS, rtol=0.35)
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
