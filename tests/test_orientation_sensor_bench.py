"""benchmarks/orientation_sensor.py: the simulated IMU's readings give the sweep's true angle when
exact, whatever the random mount and earth frame, and drift from it with a gyroscope bias."""
import numpy as np

from benchmarks.orientation_sensor import sensor_readings
from dc2core.geometry import rotation_angle_deg
from dc2core.report import sweep_angle_deg
from dc2core.simulate.case import simulate_sweep


def test_readings_keep_the_sweep_angle_and_drift_with_a_bias():
    s = simulate_sweep(7, n_frames=30, height=40, width=50)
    times = 0.1 * np.arange(s.n_frames)
    true = sweep_angle_deg(s.poses)
    for seed in range(3):
        r = sensor_readings(s.poses, times, 0.0, 0.0, np.random.default_rng(seed))
        assert abs(rotation_angle_deg(r[0, :3, :3].T @ r[-1, :3, :3]) - true) < 1e-6
        np.testing.assert_allclose(r[:, :3, 3], 0)
    errs = []
    for k in range(5):
        r = sensor_readings(s.poses, times, 2.0, 0.0, np.random.default_rng(k))
        errs.append(abs(rotation_angle_deg(r[0, :3, :3].T @ r[-1, :3, :3]) - true))
    assert max(errs) <= 2.0 * times[-1] + 1e-6 and max(errs) > 0.1  # at most bias x duration, and not nothing
