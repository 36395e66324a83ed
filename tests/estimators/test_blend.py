"""The blend estimator (the weighted mean of other estimators' motion), its file, the optional
member an input check leaves out, and the speckle-net's own pixel-spacing check."""
import json

import numpy as np
import pytest

from dc2core.errors import DC2Error, FileFormatError
from dc2core.estimators import BlendEstimator, LinearMotion, load_estimator
from dc2core.estimators.blend import BlendMember
from dc2core.sweep import Sweep

BUNDLED_BLEND = "dc2core/weights/dc2net_speckle_blend.json"


def _speckle_frames(n=6, shape=(240, 320), seed=0):
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    z = ndimage.gaussian_filter(rng.normal(size=(n, *shape)), (0, 1.5, 1.5))
    return np.clip(128 + 400 * z, 0, 255).astype(np.uint8)


def _linear(p):
    return LinearMotion(np.asarray(p, dtype=np.float64))


def test_the_blend_is_the_weighted_mean_of_its_members():
    a, b = [0.1, -0.2, 0.5, 0.3, 0.0, -0.1], [0.3, 0.2, 1.5, -0.1, 0.2, 0.1]
    blend = BlendEstimator([BlendMember(_linear(a), 1.0), BlendMember(_linear(b), 3.0)])
    est = blend.predict(Sweep(_speckle_frames(5, (32, 40)), (0.3, 0.3)))
    np.testing.assert_allclose(est.params, np.tile((np.array(a) + 3 * np.array(b)) / 4, (4, 1)))
    assert [m["weight"] for m in est.details["members"]] == [0.25, 0.75]
    assert all(m["used"] for m in est.details["members"]) and est.std is None


def test_an_optional_member_outside_its_training_range_is_left_out():
    """The bundled speckle-net, on frames of 0.5 mm pixels (twice its training sweeps' largest):
    its own check warns, so the blend keeps the other member alone, and the warning no longer
    reads as the trust verdict's 'outside the training range'."""
    speckle = load_estimator("dc2core/weights/speckle_net.json")
    coarse = Sweep(_speckle_frames(), (0.5, 0.5))
    own = speckle.predict(coarse)
    assert any("outside the training range" in w and "pixel spacing" in w for w in own.warnings)
    a = [0.05, 0.0, 0.4, 0.2, 0.0, 0.0]
    blend = BlendEstimator([BlendMember(_linear(a), 0.5), BlendMember(speckle, 0.5, optional=True)])
    est = blend.predict(coarse)
    np.testing.assert_allclose(est.params, np.tile(a, (5, 1)))
    assert [m["used"] for m in est.details["members"]] == [True, False]
    assert any(w.startswith("blend: speckle-net") and "left out" in w for w in est.warnings)
    assert not any("outside the training range" in w for w in est.warnings)
    # not optional: it stays in, with its warning
    both = BlendEstimator([BlendMember(_linear(a), 0.5), BlendMember(speckle, 0.5)]).predict(coarse)
    np.testing.assert_allclose(both.params, 0.5 * (np.tile(a, (5, 1)) + own.params))
    assert any("outside the training range" in w for w in both.warnings)


def test_the_speckle_net_checks_the_pixel_spacing_only_until_calibrated():
    speckle = load_estimator("dc2core/weights/speckle_net.json")
    lo, hi = speckle.provenance["pixel_spacing_mm_range"]
    inside = Sweep(_speckle_frames(), (hi, hi))
    assert not any("pixel spacing" in w for w in speckle.predict(inside).warnings)
    calibrated = speckle.copy()
    calibrated.provenance["calibration"] = {"pixel_spacing_mm": [0.5, 0.5]}
    warnings = calibrated.predict(Sweep(_speckle_frames(), (0.5, 0.5))).warnings
    assert not any("pixel spacing" in w for w in warnings)  # calibrated on that probe: no training-range check


def test_blend_files_load_with_relative_paths_and_round_trip(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(_linear([0, 0, 1, 0, 0, 0]).to_dict()))
    (tmp_path / "b.json").write_text(json.dumps(_linear([0, 0, 3, 0, 0, 0]).to_dict()))
    spec = {"kind": "blend", "members": [{"path": "a.json", "weight": 1}, {"path": "b.json", "weight": 1,
                                                                           "optional": True}]}
    (tmp_path / "blend.json").write_text(json.dumps(spec))
    blend = load_estimator(tmp_path / "blend.json")
    assert isinstance(blend, BlendEstimator) and blend.path == str(tmp_path / "blend.json")
    np.testing.assert_allclose(blend.predict(Sweep(_speckle_frames(3, (16, 16)), (0.3, 0.3))).params[:, 2], 2.0)
    assert blend.to_dict()["members"] == [{"path": "a.json", "weight": 1.0}, {"path": "b.json", "weight": 1.0,
                                                                              "optional": True}]
    d = blend.describe()
    assert d["kind"] == "blend" and [m["kind"] for m in d["members"]] == ["linear", "linear"]
    assert blend.primary is blend.members[0].estimator


@pytest.mark.parametrize("members, message", [
    ([{"path": "a.json"}], "at least two"),
    ([{"path": "a.json"}, {"path": "blend.json"}], "cannot itself be a blend"),
    ([{"path": "a.json", "optional": True}, {"path": "a.json", "optional": True}], "not optional"),
    ([{"path": "a.json", "weight": 0}, {"path": "a.json"}], "positive"),
    ([{"path": "a.json", "weight": "half"}, {"path": "a.json"}], "must be a number"),
    ([{"path": "a.json"}, {"path": "missing.json"}], "not found"),
    ([{"path": "a.json"}, {"weight": 1}], "needs a 'path'"),
])
def test_bad_blend_files_name_the_file(tmp_path, members, message):
    (tmp_path / "a.json").write_text(json.dumps(_linear([0, 0, 1, 0, 0, 0]).to_dict()))
    (tmp_path / "blend.json").write_text(json.dumps({"kind": "blend", "members": members}))
    with pytest.raises(FileFormatError, match=message) as e:
        load_estimator(tmp_path / "blend.json")
    assert "blend.json" in str(e.value) or "missing.json" in str(e.value)


def test_blends_are_built_checked_in_code():
    with pytest.raises(DC2Error, match="at least two"):
        BlendEstimator([BlendMember(_linear([0] * 6), 1.0)])


def test_the_bundled_blend_loads_its_two_bundled_members():
    blend = load_estimator(BUNDLED_BLEND)
    d = blend.describe()
    assert d["bundled"] and [m["kind"] for m in d["members"]] == ["registered", "speckle-net"]
    assert [m.optional for m in blend.members] == [False, True] and [m.weight for m in blend.members] == [0.5, 0.5]


def test_live_runs_a_blends_first_member_frame_by_frame():
    from dc2core.estimators import RegisteredEstimator
    from dc2core.live_tracker import CausalTracker

    tracker = CausalTracker(load_estimator(BUNDLED_BLEND))
    assert isinstance(tracker.estimator, RegisteredEstimator)
    assert tracker.inplane == "registration" and tracker.window > 2


def test_a_blend_that_used_one_member_reports_that_members_band():
    """The band goes with the estimate that was made: the blend's own where every member was
    used, the remaining member's where the others were left out."""
    from dc2core.uncertainty import DriftModel, find_drift_model

    own, members_band = DriftModel(bias_std=[0.1] * 6, noise_std=[0.1] * 6), DriftModel(bias_std=[0.2] * 6,
                                                                                       noise_std=[0.2] * 6)
    first = _linear([0.05, 0.0, 0.4, 0.2, 0.0, 0.0])
    first.uncertainty = members_band
    blend = BlendEstimator([BlendMember(first, 0.5),
                            BlendMember(load_estimator("dc2core/weights/speckle_net.json"), 0.5, optional=True)])
    blend.uncertainty = own
    coarse = blend.predict(Sweep(_speckle_frames(), (0.5, 0.5)))
    fine = blend.predict(Sweep(_speckle_frames(), (0.2, 0.2)))
    assert [m["used"] for m in fine.details["members"]] == [True, True]
    assert find_drift_model(blend, coarse) is members_band
    assert find_drift_model(blend, fine) is own and find_drift_model(blend) is own


def test_registrations_are_shared_only_inside_the_context(monkeypatch):
    import dc2core.estimators.registration as reg

    calls = []
    real = reg._register_sweep

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(reg, "_register_sweep", counting)
    frames = _speckle_frames(4, (64, 80))
    field = np.ones((64, 80), bool)
    cfg = reg.RegistrationConfig(max_side=64)
    with reg.shared_registrations():
        a = reg.register_sweep(frames, (0.3, 0.3), field, cfg)
        a["params"][:] = 99  # a caller's change does not reach the next caller
        b = reg.register_sweep(frames, (0.3, 0.3), field.copy(), cfg)
        reg.register_sweep(frames, (0.3, 0.3), field, reg.RegistrationConfig(max_side=48))  # other settings
    assert len(calls) == 2 and not np.any(b["params"] == 99)
    np.testing.assert_array_equal(b["params"], reg.register_sweep(frames, (0.3, 0.3), field, cfg)["params"])
    assert len(calls) == 3 and reg._SHARED["cache"] == {}  # outside: computed again, nothing kept


def test_an_optional_member_that_cannot_estimate_is_left_out_and_a_required_one_fails():
    a = [0.05, 0.0, 0.4, 0.2, 0.0, 0.0]
    sweep = Sweep(_speckle_frames(4, (32, 40)), (0.3, 0.3))
    est = BlendEstimator([BlendMember(_linear(a), 1.0), BlendMember(LinearMotion(), 1.0, optional=True)]).predict(sweep)
    np.testing.assert_allclose(est.params, np.tile(a, (3, 1)))
    assert [m["used"] for m in est.details["members"]] == [True, False]
    assert any("could not estimate this sweep" in w and "before fit" in w for w in est.warnings)
    with pytest.raises(DC2Error, match="before fit"):
        BlendEstimator([BlendMember(LinearMotion(), 1.0), BlendMember(_linear(a), 1.0)]).predict(sweep)
