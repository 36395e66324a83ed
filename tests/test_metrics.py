"""Known-answer tests of dc2core.metrics."""
import numpy as np
import pytest
from scipy import stats

from dc2core.errors import DC2Error
from dc2core.geometry import integrate, params_to_matrix, poses_to_params
from dc2core.metrics import (align_first, landmark_errors, motion_correlation, paired_ttest, pixel_errors,
                             roi_corners, segmentation_metrics, summarize, trajectory_metrics)

SPACING = (0.2, 0.3)
SHAPE = (50, 40)  # H, W


def _sweep(params_per_gap, t):
    return integrate(np.tile(np.asarray(params_per_gap, float), (t - 1, 1)))


def test_roi_corners_full_frame_and_box():
    c = roi_corners(SHAPE, SPACING)
    np.testing.assert_allclose(c[:, :2], [[0, 0], [39 * 0.2, 0], [0, 49 * 0.3], [39 * 0.2, 49 * 0.3]])
    c = roi_corners(SHAPE, SPACING, roi=(10, 5, 20, 15))
    np.testing.assert_allclose(c[:, :2], [[1.0, 3.0], [2.8, 3.0], [1.0, 5.7], [2.8, 5.7]])


@pytest.mark.parametrize("roi", [(0, 0, 0, 10), (5, 5, 60, 10), (-1, 0, 10, 10)])
def test_roi_corners_rejects_bad_box(roi):
    with pytest.raises(DC2Error, match="roi"):
        roi_corners(SHAPE, SPACING, roi=roi)


def test_perfect_trajectory_scores_zero():
    rng = np.random.default_rng(0)
    true = integrate(rng.normal(0, [0.3, 0.3, 1, 1, 1, 1], size=(20, 6)))
    m = trajectory_metrics(true, true.copy(), spacing=SPACING, frame_shape=SHAPE)
    for k in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "final_drift_centre_mm", "drift_rate_percent"):
        assert m[k] == pytest.approx(0.0, abs=1e-9), k
    assert m["sweep_length_mm"] > 0 and m["n_frames"] == 21
    px = pixel_errors(true, true, spacing=SPACING, frame_shape=SHAPE, step=3)
    assert px["gpe_mm"] == pytest.approx(0, abs=1e-9) and px["lpe_mm"] == pytest.approx(0, abs=1e-9)


def test_constant_translation_bias_per_gap():
    t = 11
    true = _sweep([0, 0, 1.0, 0, 0, 0], t)          # 1 mm per gap along z: sweep length 10 mm
    pred = _sweep([0, 0, 1.1, 0, 0, 0], t)          # 0.1 mm too much per gap
    m = trajectory_metrics(true, pred, spacing=SPACING, frame_shape=SHAPE)
    assert m["final_drift_mm"] == pytest.approx(1.0)          # 10 gaps x 0.1 mm, same for every corner
    assert m["final_drift_centre_mm"] == pytest.approx(1.0)
    assert m["sweep_length_mm"] == pytest.approx(10.0)
    assert m["drift_rate_percent"] == pytest.approx(10.0)
    assert m["distance_error_mm"] == pytest.approx(0.1 * np.mean(np.arange(t)))  # 0.5 mm
    assert m["frame_error_mm"] == pytest.approx(0.1)
    px = pixel_errors(true, pred, spacing=SPACING, frame_shape=SHAPE)
    assert px["gpe_mm"] == pytest.approx(0.1 * np.mean(np.arange(1, t)))        # frames 1..10
    assert px["lpe_mm"] == pytest.approx(0.1)


def test_rotation_bias_about_x():
    theta = 2.0
    true = _sweep([0, 0, 1.0, 0, 0, 0], 2)
    pred = _sweep([0, 0, 1.0, theta, 0, 0], 2)
    # Rx(theta) moves (x, y, 0) by |y| * 2 sin(theta/2); corner depths are 0, 0, ymax, ymax.
    ymax = (SHAPE[0] - 1) * SPACING[1]
    expect = ymax * 2 * np.sin(np.deg2rad(theta) / 2) / 2
    m = trajectory_metrics(true, pred, spacing=SPACING, frame_shape=SHAPE)
    assert m["final_drift_mm"] == pytest.approx(expect)
    assert m["frame_error_mm"] == pytest.approx(expect)
    assert m["distance_error_mm"] == pytest.approx(expect / 2)
    assert m["drift_rate_percent"] == pytest.approx(100 * expect / 1.0)
    # the ROI centre sits at depth ymax/2
    assert m["final_drift_centre_mm"] == pytest.approx(ymax / 2 * 2 * np.sin(np.deg2rad(theta) / 2))
    # an ROI on the top rows (depth 0) sees no error from a rotation about x
    m0 = trajectory_metrics(true, pred, spacing=SPACING, frame_shape=SHAPE, roi=(0, 0, 1, 40))
    assert m0["final_drift_mm"] == pytest.approx(0, abs=1e-12)


def test_frame_error_does_not_accumulate():
    true = _sweep([0, 0, 1.0, 0, 0, 0], 30)
    pred = _sweep([0.05, 0, 1.0, 0, 0, 0], 30)
    m = trajectory_metrics(true, pred, spacing=SPACING, frame_shape=SHAPE)
    assert m["frame_error_mm"] == pytest.approx(0.05)
    assert m["final_drift_mm"] == pytest.approx(29 * 0.05)


def test_single_frame_and_static_sweep_give_nan_where_undefined():
    one = np.eye(4)[None]
    m = trajectory_metrics(one, one, spacing=SPACING, frame_shape=SHAPE)
    assert np.isnan(m["frame_error_mm"]) and np.isnan(m["drift_rate_percent"])


def test_align_first_keeps_relative_motion():
    rng = np.random.default_rng(1)
    true = integrate(rng.normal(size=(8, 6)), anchor=params_to_matrix([5, -3, 2, 10, 20, -30]))
    pred = integrate(rng.normal(size=(8, 6)))
    al = align_first(pred, true)
    np.testing.assert_allclose(al[0], true[0], atol=1e-12)
    np.testing.assert_allclose(poses_to_params(al), poses_to_params(pred), atol=1e-9)


@pytest.mark.parametrize("bad", [np.eye(4), np.zeros((3, 4, 4, 1)), np.full((2, 4, 4), np.nan)])
def test_trajectory_metrics_rejects_bad_poses(bad):
    with pytest.raises(DC2Error):
        trajectory_metrics(bad, bad, spacing=SPACING, frame_shape=SHAPE)


def test_trajectory_metrics_rejects_mismatched_lengths():
    with pytest.raises(DC2Error, match="same shape"):
        trajectory_metrics(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (4, 1, 1)), spacing=SPACING, frame_shape=SHAPE)


def test_segmentation_metrics_known_answers():
    a = np.zeros((4, 10, 10), np.uint8)
    a[:, :5] = 1
    s = segmentation_metrics(a, a, 8.0)
    assert s["dice"] == 1.0 and s["volume_error_cc"] == 0.0
    assert s["volume_true_cc"] == pytest.approx(200 * 8 / 1000)
    s = segmentation_metrics(a, 1 - a, 8.0)
    assert s["dice"] == 0.0 and s["volume_error_cc"] == 0.0
    b = np.zeros_like(a)
    b[:, :, :5] = 1  # overlap = a quarter of the grid, each half of it
    s = segmentation_metrics(a, b, 1.0)
    assert s["dice"] == pytest.approx(0.5)
    s = segmentation_metrics(a, np.zeros_like(a), 1.0)
    assert s["dice"] == 0.0 and s["volume_error_cc"] == pytest.approx(0.2)
    assert segmentation_metrics(b * 0, b * 0, 1.0)["dice"] == 1.0


def test_segmentation_metrics_rejects_bad_input():
    with pytest.raises(DC2Error, match="same grid"):
        segmentation_metrics(np.zeros((2, 2)), np.zeros((2, 3)), 1.0)
    with pytest.raises(DC2Error, match="voxel_volume"):
        segmentation_metrics(np.zeros((2, 2)), np.zeros((2, 2)), 0.0)


def test_motion_correlation():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(30, 6))
    np.testing.assert_allclose(motion_correlation(x, 2 * x + 1), np.ones(6))
    np.testing.assert_allclose(motion_correlation(x, -x), -np.ones(6))
    y = rng.normal(size=(30, 6))
    expect = [stats.pearsonr(x[:, d], y[:, d])[0] for d in range(6)]
    np.testing.assert_allclose(motion_correlation(x, y), expect)
    c = x.copy()
    c[:, 2] = 1.0
    r = motion_correlation(x, c)
    assert np.isnan(r[2]) and np.isfinite(r[[0, 1, 3, 4, 5]]).all()
    with pytest.raises(DC2Error):
        motion_correlation(x, x[:, :5])


def test_landmark_errors_translation_bias():
    true = _sweep([0, 0, 1.0, 0, 0, 0], 6)
    pred = _sweep([0, 0.2, 1.0, 0, 0, 0], 6)
    lm = [(0, 3, 3), (2, 10, 4), (5, 1.5, 7.25)]
    e = landmark_errors(true, pred, lm, spacing=SPACING)
    assert e["gle_mm"] == pytest.approx((0 + 0.4 + 1.0) / 3)
    assert e["lle_mm"] == pytest.approx(0.2)
    assert np.isnan(landmark_errors(true, pred, [(0, 1, 1)], spacing=SPACING)["lle_mm"])
    with pytest.raises(DC2Error, match="frame"):
        landmark_errors(true, pred, [(6, 1, 1)], spacing=SPACING)


def test_pixel_errors_subsample_matches_rotation_formula():
    true = _sweep([0, 0, 1.0, 0, 0, 0], 2)
    pred = _sweep([0, 0, 1.0, 0, 0, 3.0], 2)  # rotation about z: error = radius * 2 sin(theta/2)
    px = pixel_errors(true, pred, spacing=(1.0, 1.0), frame_shape=(9, 9), step=4)
    r = np.hypot(*np.meshgrid([0, 4, 8], [0, 4, 8]))
    assert px["gpe_mm"] == pytest.approx(r.mean() * 2 * np.sin(np.deg2rad(3.0) / 2))


def test_paired_ttest_matches_scipy_and_drops_nan():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=12), rng.normal(0.5, 1, size=12)
    r = paired_ttest(a, b)
    ref = stats.ttest_rel(a, b)
    assert r.statistic == pytest.approx(ref.statistic) and r.pvalue == pytest.approx(ref.pvalue) and r.n == 12
    a2 = np.append(a, np.nan)
    b2 = np.append(b, 1.0)
    assert paired_ttest(a2, b2).pvalue == pytest.approx(ref.pvalue)
    assert np.isnan(paired_ttest(a, a).pvalue)
    with pytest.raises(DC2Error):
        paired_ttest(a, b[:5])


def test_summarize():
    rows = [{"x": 1.0, "y": 2, "name": "a"}, {"x": 3.0, "y": float("nan"), "name": "b"}]
    s = summarize(rows)
    assert set(s) == {"x", "y"}
    assert s["x"] == {"mean": 2.0, "std": pytest.approx(np.sqrt(2)), "n": 2}
    assert s["y"]["n"] == 1 and s["y"]["std"] is None  # one value: the std is undefined, not 0


def test_pixel_errors_equal_transforming_every_pixel():
    """GPE / LPE by the per-row quadratic form equal the brute force: every pixel of a 30 x 40
    frame carried by both random trajectories, the distances averaged."""
    from dc2core.geometry import integrate, invert_rigid, params_to_matrix
    from dc2core.metrics import pixel_errors

    rng = np.random.default_rng(3)
    a = integrate(params_to_matrix(rng.normal(size=(12, 6)) * [0.3, 0.3, 0.6, 1.0, 1.0, 1.0]))
    b = integrate(params_to_matrix(rng.normal(size=(12, 6)) * [0.3, 0.3, 0.6, 1.0, 1.0, 1.0]))
    rows, cols = np.meshgrid(np.arange(30), np.arange(40), indexing="ij")
    pts = np.stack([cols.ravel() * 0.25, rows.ravel() * 0.4, 0 * rows.ravel(), 1 + 0 * rows.ravel()], axis=1)

    def brute(x, y):
        return np.mean([np.linalg.norm((xi - yi)[:3] @ pts.T, axis=0).mean() for xi, yi in zip(x, y)])

    px = pixel_errors(a, b, spacing=(0.25, 0.4), frame_shape=(30, 40))
    assert px["gpe_mm"] == pytest.approx(brute(invert_rigid(a[0]) @ a[1:], invert_rigid(b[0]) @ b[1:]), rel=1e-12)
    assert px["lpe_mm"] == pytest.approx(brute(invert_rigid(a[:-1]) @ a[1:], invert_rigid(b[:-1]) @ b[1:]), rel=1e-12)


def test_tilt_lever_is_the_pivots_height_above_the_image_origin():
    """Gaps that tilt about an axis L mm above the image origin (y = -L: depth points down) have
    tZ = L aX in radians, whatever the tilt per gap; without tilt there is no lever."""
    from dc2core.geometry import matrix_to_params, params_to_matrix
    from dc2core.metrics import tilt_lever_mm

    for lever in (15.0, 47.0, -4.0):
        up, down = np.eye(4), np.eye(4)
        up[1, 3], down[1, 3] = -lever, lever
        gaps = [up @ params_to_matrix([0, 0, 0, a, 0, 0]) @ down for a in np.linspace(-0.8, 0.9, 40)]
        params = np.stack([matrix_to_params(m) for m in gaps])
        assert tilt_lever_mm(params) == pytest.approx(lever, rel=2e-3)
    assert np.isnan(tilt_lever_mm(np.zeros((10, 6))))
    assert np.isnan(tilt_lever_mm(params[:2]))
    with pytest.raises(DC2Error, match="must be"):
        tilt_lever_mm(np.zeros((10, 5)))
