"""dc2core.live_tracker.CausalTiltScale: dc2 live's causal poses turned as an orientation sensor says."""
import numpy as np
import pytest

from dc2core.geometry import integrate, params_to_matrix, rotation_angle_deg
from dc2core.live_tracker import CausalReadings, CausalTiltScale, _product

MOUNT = params_to_matrix([0, 0, 0, 30.0, -70.0, 15.0])[:3, :3]
EARTH = params_to_matrix([0, 0, 0, -5.0, 12.0, 160.0])[:3, :3]


def _sweep(t=200, tilt_read=0.6, seed=0):
    """(true poses, the estimate's poses with its tilt read ``tilt_read`` times too small, IMU readings)."""
    rng = np.random.default_rng(seed)
    true = np.tile([0.02, 0.01, 0.05, 0.2, 0.01, 0.01], (t - 1, 1)) + rng.normal(0, 0.003, (t - 1, 6))
    est = true.copy()
    est[:, 3] *= tilt_read
    p, e = integrate(true), integrate(est)
    return p, e, [EARTH @ p[k, :3, :3] @ MOUNT.T for k in range(t)]  # a sensor's reading: earth <- sensor


def test_the_tilt_scale_converges_and_the_pose_turns_as_the_sensor_did():
    p, e, imu = _sweep()
    c = CausalTiltScale()
    out = np.array([c.add(e[k], imu[k]) for k in range(len(e))])
    assert c.k == pytest.approx(1 / 0.6, rel=1e-6)
    for k, tol in ((30, 0.2), (60, 0.05), (120, 0.05), (len(e) - 1, 0.05)):  # as far as the sensor has turned
        assert rotation_angle_deg(out[k, :3, :3]) == pytest.approx(rotation_angle_deg(p[k, :3, :3]), abs=tol)
    np.testing.assert_allclose(out[-1], p[-1], atol=1e-6)  # the estimate's one error, its tilt's scale, undone
    assert rotation_angle_deg(e[-1, :3, :3]) < 0.7 * rotation_angle_deg(out[-1, :3, :3])  # the estimate alone turns less
    assert np.allclose(out[:8], e[:8], atol=1e-9)  # below MIN_DEG of turn nothing is scaled yet


def test_a_sensor_whose_first_readings_are_missing_turns_from_its_first_reading():
    p, e, imu = _sweep()
    c = CausalTiltScale()
    for k in range(len(e)):
        last = c.add(e[k], imu[k] if k >= 5 else None)
    assert c.frames_without_reading == 5 and c.k == pytest.approx(1 / 0.6, rel=1e-6)
    np.testing.assert_allclose(last, p[-1], atol=1e-6)


def test_without_readings_the_poses_are_the_estimates_own():
    _, e, _ = _sweep(t=40)
    c = CausalTiltScale()
    out = np.array([c.add(e[k], None) for k in range(len(e))])
    np.testing.assert_allclose(out, e, atol=1e-9)
    assert c.frames_scaled == 0 and c.k == 1.0


def test_the_scale_is_held_within_its_range():
    p, e, imu = _sweep(tilt_read=0.1)  # an estimate 10x short: more than K_RANGE allows
    c = CausalTiltScale()
    for k in range(len(e)):
        c.add(e[k], imu[k])
    assert c.k == pytest.approx(CausalTiltScale.K_RANGE[1])


def test_pairwise_product_equals_the_sequential_chain():
    m = params_to_matrix(np.random.default_rng(1).normal(0, 1, (37, 6)))
    seq = np.eye(4)
    for x in m:
        seq = seq @ x
    np.testing.assert_allclose(_product(m), seq, atol=1e-9)
    np.testing.assert_allclose(_product(m[:0]), np.eye(4))


def test_a_glitched_reading_moves_one_pose_little_and_a_roll_is_not_scaled():
    p, e, imu = _sweep()
    c = CausalTiltScale()
    out = []
    for k in range(len(e)):
        r = imu[k] if k != 100 else imu[k] @ params_to_matrix([0, 0, 0, 90.0, 0, 0])[:3, :3]  # one reading 90 deg off
        out.append(c.add(e[k], r))
    out = np.array(out)
    assert abs(rotation_angle_deg(out[100, :3, :3]) - rotation_angle_deg(p[100, :3, :3])) < 0.5
    assert c.readings_left_out == 1
    # a turn that is mostly roll (az), with the sensor seeing more of it: the tilt is not stretched to match
    rng = np.random.default_rng(2)
    roll = np.tile([0.0, 0.0, 0.05, 0.02, 0.0, 0.3], (99, 1)) + rng.normal(0, 0.002, (99, 6))
    est = roll.copy()
    est[:, 5] *= 0.6
    pt, et = integrate(roll), integrate(est)
    c = CausalTiltScale()
    for k in range(100):
        c.add(et[k], EARTH @ pt[k, :3, :3] @ MOUNT.T)
    assert c.k == 1.0 and c.frames_scaled == 0


def test_each_frame_takes_its_own_reading_and_none_from_a_sensor_that_stopped():
    r = CausalReadings()
    assert r.for_frame(1000.0, 5.0) is None
    rots = [params_to_matrix([0, 0, 0, k, 0, 0])[:3, :3] for k in range(4)]
    for k in range(3):
        r.add(1000.0 + k / 30, 5.0 + k / 30, rots[k])
    assert np.array_equal(r.for_frame(1000.0 + 1 / 30, 5.1), rots[1])  # stamped: its own, not the latest
    assert np.array_equal(r.for_frame(1000.0 + 3 / 30, 5.2), rots[2])  # its own not here yet: the one before
    assert r.for_frame(1000.0 + 20 / 30, 5.8) is None  # the sensor stopped 0.6 s ago
    # unstamped (0): the latest to arrive, while it is fresh
    u = CausalReadings()
    u.add(0.0, 5.0, rots[0])
    u.add(0.0, 5.03, rots[1])
    assert np.array_equal(u.for_frame(0.0, 5.05), rots[1]) and u.for_frame(0.0, 5.5) is None
