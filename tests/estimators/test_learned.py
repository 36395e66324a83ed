"""Sliding-window inference: coverage, SE(3) averaging, streaming, known answers, warnings."""
import numpy as np
import pytest
import torch

from dc2core.checkpoint import MotionModel
from dc2core.config import preset
from dc2core.errors import SweepError
from dc2core.geometry import integrate, params_to_matrix, poses_to_params
from dc2core.estimators.learned import estimate_motion, gap_motions, window_starts
from dc2core.models import build_model
from dc2core.training.synthetic import make_tracked_sweep as _make, speckle_volume

VOL = speckle_volume((64, 64, 64), seed=0)


def make_tracked_sweep(*a, **kw):
    return _make(*a, volume=VOL, **kw)


def tiny_model(n=4, bias=None, seed=0, training_data=None):
    cfg = preset("small").override(model={"n_frames": n, "size": 32, "widths": (16, 32, 64, 128), "stem_width": 8,
                                          "cardinality": 8})
    torch.manual_seed(seed)
    net = build_model(cfg.model)
    scale = np.array([0.1, 0.1, 0.3, 0.2, 0.2, 0.2])
    if bias is not None:  # a network that always answers `bias` (mm/deg): a known-answer oracle
        torch.nn.init.zeros_(net.head.weight)
        with torch.no_grad():
            net.head.bias.copy_(torch.as_tensor(np.asarray(bias) / scale, dtype=torch.float32))
    return MotionModel(net=net.eval(), config=cfg, label_scale=scale, device=torch.device("cpu"),
                       training_data=training_data or {})


@pytest.mark.parametrize("t,n,stride", [(10, 4, 1), (10, 4, 3), (7, 7, 2), (20, 5, 4)])
def test_windows_cover_every_gap(t, n, stride):
    s = window_starts(t, n, stride)
    assert s[0] == 0 and s[-1] == t - n and np.all(np.diff(s) > 0)
    covered = np.zeros(t - 1, bool)
    for k in s:
        covered[k:k + n - 1] = True
    assert covered.all()


def test_gap_average_is_on_se3_and_exact_for_equal_estimates():
    p = np.array([[0.1, 0.2, 0.3, 1.0, -2.0, 3.0]])
    starts = window_starts(12, 4, 1)
    got = gap_motions(starts, np.repeat(p, len(starts), 0), 11, 4)
    np.testing.assert_allclose(got, np.repeat(params_to_matrix(p), 11, 0), atol=1e-12)
    # two windows over one gap with rotations +-10 deg about z: the SE(3) mean is the identity rotation
    wp = np.array([[1.0, 0, 0, 0, 0, 10.0], [3.0, 0, 0, 0, 0, -10.0]])
    mid = gap_motions(np.array([0, 1]), wp, 2, 2)
    np.testing.assert_allclose(mid[0], params_to_matrix(wp[0]), atol=1e-12)
    both = gap_motions(np.array([0, 1]), wp, 2, 3)  # N = 3: both windows cover gap 1
    np.testing.assert_allclose(both[1][:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(both[1][:3, 3], [2.0, 0, 0], atol=1e-12)


def test_constant_motion_oracle_recovers_the_trajectory():
    """A constant-velocity sweep and a network that answers that velocity: the poses come back exactly."""
    motion = np.array([0.05, -0.02, 0.3, 0.2, -0.1, 0.15])
    poses = integrate(np.repeat(motion[None], 29, 0))
    sweep = make_tracked_sweep(30, 40, 40, seed=1).with_(poses=poses)
    est = estimate_motion(tiny_model(bias=motion), sweep, stride=2, batch_size=5)
    assert est.params.shape == (29, 6) and est.motions.shape == (29, 4, 4)
    np.testing.assert_allclose(est.params, poses_to_params(poses), atol=1e-4)
    np.testing.assert_allclose(integrate(est.motions), poses, atol=1e-3)
    assert est.warnings == ()


def test_streaming_in_chunks_equals_one_chunk():
    sweep = make_tracked_sweep(25, 40, 40, seed=2)
    m = tiny_model(seed=3)
    a = estimate_motion(m, sweep, chunk_frames=6, batch_size=3)
    b = estimate_motion(m, sweep, chunk_frames=1000, batch_size=64)
    np.testing.assert_allclose(a.details["window_params"], b.details["window_params"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(a.motions, b.motions, rtol=1e-4, atol=1e-6)
    assert len(a.details["window_starts"]) == 25 - 4 + 1


def test_too_few_frames_raises():
    with pytest.raises(SweepError, match="at least 4 frames"):
        estimate_motion(tiny_model(), make_tracked_sweep(3, 40, 40))


def test_input_outside_the_training_range_warns():
    td = {"spacing_mm": [0.1, 0.12], "network_pixel_mm": [0.1, 0.12]}
    est = estimate_motion(tiny_model(training_data=td), make_tracked_sweep(8, 40, 40, spacing=(0.5, 0.5)))
    assert any("pixel spacing" in w for w in est.warnings) and any("network pixel" in w for w in est.warnings)


def test_progress_reports_windows():
    class Rec:
        def __init__(self):
            self.calls = []

        def stage(self, name, total=None):
            self.calls.append(("stage", name, total))

        def update(self, done, total, **kw):
            self.calls.append(("update", done, total))

    rec = Rec()
    estimate_motion(tiny_model(), make_tracked_sweep(10, 40, 40), batch_size=4, progress=rec)
    assert rec.calls[0] == ("stage", "motion", 7) and rec.calls[-1] == ("update", 7, 7)


def test_stride_above_n_minus_1_is_refused():
    from dc2core.errors import DC2Error

    with pytest.raises(DC2Error, match="N - 1 = 3"):
        window_starts(20, 4, 4)
    assert list(window_starts(5, 2, 1)) == [0, 1, 2, 3]


def test_a_field_deeper_than_any_training_sweep_is_flagged():
    """The abdominal probe's 100 mm fan (a field 107 mm deep) lies outside the bundled model's
    training fields (50-79 mm deep) although its network pixel, frame height and fan width do not;
    the bundled model did worse than constant motion on it (docs/results.md), so it is said."""
    from dc2core.checkpoint import BUNDLED, load_motion_model
    from dc2core.estimators.learned import input_warnings
    from dc2core.preprocess import fit_preprocess
    from dc2core.simulate.case import probe_for_family, simulate_sweep

    m = load_motion_model(BUNDLED)
    lo, hi = m.training_data["field_depth_mm"]
    deep = simulate_sweep(1, n_frames=8, height=240, width=320, probe=probe_for_family("abdominal", 1, height=240, width=320))
    ws = input_warnings(m, fit_preprocess(deep, m.config.preprocess))
    assert [w for w in ws if w.startswith("imaging field depth")], ws
    assert f"outside the training range [{lo:.3g}, {hi:.3g}] mm" in next(w for w in ws if "field depth" in w)
    usual = simulate_sweep(2, n_frames=8, height=240, width=320)  # the training generator's own probe
    assert not [w for w in input_warnings(m, fit_preprocess(usual, m.config.preprocess)) if "field depth" in w]
