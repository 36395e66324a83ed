"""An orientation sensor (an IMU) on the simulated probe, as PLUS records one.

PLUS's PhidgetSpatial (and similar MARG sensors) give, per frame, ``OrientationSensorToTracker``:
the sensor's orientation in its own earth frame (the "Tracker": gravity and magnetic north), a
rotation without translation. Here that is ``E R_image(t) M^T Err(t)``: ``R_image`` the frame's true
orientation, ``M`` the sensor's mount on the probe and ``E`` its earth frame (both drawn at random:
nobody calibrated the sensor to the image, and ``dc2 reconstruct --orientation-sensor`` needs no
calibration), and ``Err`` the sensor's error: a gyroscope bias (a rotation about a random axis that
grows at ``bias_deg_s`` from the first frame) and white noise of ``noise_deg`` per reading. Not
modelled: a mount that slips, magnetic disturbance, latency.
"""
from __future__ import annotations

import numpy as np

__all__ = ["NAME", "orientation_readings", "rotation_about"]

#: The transform name PLUS gives the sensor's reading.
NAME = "OrientationSensorToTracker"


def rotation_about(axis, deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = np.radians(deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def orientation_readings(poses, times, *, bias_deg_s: float = 0.0, noise_deg: float = 0.0,
                         rng: np.random.Generator | int = 0) -> np.ndarray:
    """(T, 4, 4) the sensor's readings for frame_to_world ``poses`` (T, 4, 4) at ``times`` (T,) s
    (module docstring); ``rng`` draws the mount, the earth frame and the errors."""
    rng = np.random.default_rng(rng)
    mount = rotation_about(rng.normal(size=3), rng.uniform(0, 180))
    earth = rotation_about(rng.normal(size=3), rng.uniform(0, 180))
    axis = rng.normal(size=3)
    times = np.asarray(times, dtype=np.float64)
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    for k, (pose, t) in enumerate(zip(poses, times)):
        err = rotation_about(axis, bias_deg_s * (t - times[0])) @ rotation_about(rng.normal(size=3),
                                                                                   abs(rng.normal(0, noise_deg)))
        out[k, :3, :3] = earth @ np.asarray(pose)[:3, :3] @ mount.T @ err
    return out
