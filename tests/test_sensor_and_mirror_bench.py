"""benchmarks/sensor_and_mirror.py: the mount found from a sweep, and the rotations it gives."""
import numpy as np

from benchmarks.sensor_and_mirror import mount_fit, sensor_rotations
from dc2core.geometry import integrate, params_to_matrix
from dc2core.simulate.imu import rotation_about

MOUNT, EARTH = rotation_about([0.3, -1.0, 0.4], 37.0), rotation_about([1.0, 0.2, -0.5], 71.0)


def _readings(params):
    """The IMU's readings S_t = E R_t M^T of the sweep ``params`` (as dc2core.simulate.imu writes them)."""
    poses = integrate(np.stack([params_to_matrix(p) for p in params]))
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :3] = np.einsum("ij,tjk,lk->til", EARTH, poses[:, :3, :3], MOUNT)
    return poses, out


def test_the_mount_is_found_from_the_sweep():
    true = np.tile([0.1, -0.05, 0.3, 0.8, -0.3, 0.2], (20, 1))
    true[10:, 3] = -0.5  # a reversal of the tilt: rotations about more than one axis
    poses, r = _readings(true)
    rel = np.einsum("ji,tjk->tik", r[0, :3, :3], r[:, :3, :3])
    np.testing.assert_allclose(mount_fit(poses[:, :3, :3], rel), MOUNT, atol=1e-6)
    np.testing.assert_allclose(sensor_rotations(true, r, tilt_only=False), true, atol=1e-6)


def test_the_sensor_replaces_a_misread_rotation_and_keeps_the_translations():
    true = np.tile([0.1, -0.05, 0.3, 0.8, -0.3, 0.2], (20, 1))  # one axis: a scaled estimate nearly keeps it
    _, r = _readings(true)
    wrong = true.copy()
    wrong[:, 3:] *= 0.6  # the estimate reads every rotation 40 % short (Euler angles: nearly the same axis)
    fixed = sensor_rotations(wrong, r, tilt_only=False)
    np.testing.assert_allclose(fixed[:, 3:], true[:, 3:], atol=2e-3)  # deg, from 0.08-0.32 off
    np.testing.assert_allclose(fixed[:, :3], wrong[:, :3])
    tilt = sensor_rotations(wrong, r, tilt_only=True)
    np.testing.assert_allclose(tilt[:, 4:], wrong[:, 4:])  # only ax taken from the sensor
    assert np.all(np.abs(tilt[:, 3] - true[:, 3]) < np.abs(wrong[:, 3] - true[:, 3]))
