"""SE(3) helpers: 6-DOF parameters, relative motion, integration, averaging.

Convention
----------
A 6-DOF vector is ``(tx, ty, tz, ax, ay, az)``: translation in **mm**, rotation
angles in **degrees**. The rotation is ``R = Rz(az) @ Ry(ay) @ Rx(ax)``: extrinsic
rotations about the fixed x, then y, then z axes (``sxyz`` in transforms3d's
naming, the convention of the public DCL-Net code). The matrix is
``[[R, t], [0, 0, 0, 1]]``. ``ay`` lies in [-90, 90]; at ``|ay| = 90`` (gimbal
lock) the decomposition returns ``az = 0`` and folds the rotation into ``ax``.

Inter-frame motion of gap ``i`` is ``inv(F_i) @ F_(i+1)`` with ``F_i`` frame i's
``frame_to_world``: the motion expressed in frame i's own image frame.
Integration is the inverse: ``F_(i+1) = F_i @ M_i``.

Every function takes a batch shape ``(*, 4, 4)`` or ``(*, 6)``.
"""
from __future__ import annotations

import numpy as np

from .errors import GeometryError

__all__ = [
    "params_to_matrix", "matrix_to_params", "invert_rigid", "relative_motion",
    "poses_to_params", "integrate", "segment_mean", "average_rigid",
    "orthonormalize", "quaternion_from_matrix", "matrix_from_quaternion", "rotation_angle_deg", "total_angle_deg",
    "scale_tilt_to_angle",
]

_GIMBAL_EPS = 1e-9


def params_to_matrix(params) -> np.ndarray:
    """(*, 6) [mm, deg] -> (*, 4, 4) rigid transforms."""
    p = np.asarray(params, dtype=np.float64)
    if p.shape[-1:] != (6,):
        raise GeometryError(f"6-DOF parameters must have last dimension 6, got shape {p.shape}")
    ax, ay, az = np.deg2rad(p[..., 3]), np.deg2rad(p[..., 4]), np.deg2rad(p[..., 5])
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    m = np.zeros(p.shape[:-1] + (4, 4))
    m[..., 0, 0] = cz * cy
    m[..., 0, 1] = cz * sy * sx - sz * cx
    m[..., 0, 2] = cz * sy * cx + sz * sx
    m[..., 1, 0] = sz * cy
    m[..., 1, 1] = sz * sy * sx + cz * cx
    m[..., 1, 2] = sz * sy * cx - cz * sx
    m[..., 2, 0] = -sy
    m[..., 2, 1] = cy * sx
    m[..., 2, 2] = cy * cx
    m[..., :3, 3] = p[..., :3]
    m[..., 3, 3] = 1.0
    return m


def matrix_to_params(mat) -> np.ndarray:
    """(*, 4, 4) rigid -> (*, 6) [mm, deg]; inverse of :func:`params_to_matrix`."""
    m = np.asarray(mat, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise GeometryError(f"transforms must have shape (*, 4, 4), got {m.shape}")
    r = m[..., :3, :3]
    s = np.clip(-r[..., 2, 0], -1.0, 1.0)
    ay = np.arcsin(s)
    cy = np.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2)
    regular = cy > _GIMBAL_EPS
    ax = np.where(regular, np.arctan2(r[..., 2, 1], r[..., 2, 2]), 0.0)
    az = np.where(regular, np.arctan2(r[..., 1, 0], r[..., 0, 0]), 0.0)
    # Gimbal lock: az := 0, ax carries the remaining rotation about the common axis.
    lock_ax = np.where(s > 0, np.arctan2(r[..., 0, 1], r[..., 1, 1]), np.arctan2(-r[..., 0, 1], r[..., 1, 1]))
    ax = np.where(regular, ax, lock_ax)
    ay = np.where(regular, ay, np.sign(s) * np.pi / 2)
    out = np.empty(m.shape[:-2] + (6,))
    out[..., :3] = m[..., :3, 3]
    out[..., 3] = np.rad2deg(ax)
    out[..., 4] = np.rad2deg(ay)
    out[..., 5] = np.rad2deg(az)
    return out


def invert_rigid(mat) -> np.ndarray:
    """Exact inverse of (*, 4, 4) rigid transforms (R^T, -R^T t)."""
    m = np.asarray(mat, dtype=np.float64)
    inv = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def relative_motion(poses) -> np.ndarray:
    """(T, 4, 4) frame_to_world -> (T-1, 4, 4) motions ``inv(F_i) @ F_(i+1)``."""
    f = np.asarray(poses, dtype=np.float64)
    if f.ndim != 3 or f.shape[1:] != (4, 4) or f.shape[0] < 2:
        raise GeometryError(f"poses must be (T >= 2, 4, 4), got {f.shape}")
    return invert_rigid(f[:-1]) @ f[1:]


def poses_to_params(poses) -> np.ndarray:
    """(T, 4, 4) frame_to_world -> (T-1, 6) inter-frame motion parameters [mm, deg]."""
    return matrix_to_params(relative_motion(poses))


def integrate(motions, anchor=None) -> np.ndarray:
    """Chain inter-frame motions into poses.

    Args:
        motions: (T-1, 4, 4) matrices or (T-1, 6) parameters [mm, deg].
        anchor: (4, 4) pose of frame 0 (default identity: world = frame 0's image frame).

    Returns:
        (T, 4, 4) frame_to_world, ``F_0 = anchor``, ``F_(i+1) = F_i @ M_i``.
    """
    m = np.asarray(motions, dtype=np.float64)
    if m.ndim == 2 and m.shape[1] == 6:
        m = params_to_matrix(m)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise GeometryError(f"motions must be (T-1, 6) or (T-1, 4, 4), got {m.shape}")
    out = np.empty((m.shape[0] + 1, 4, 4))
    out[0] = np.eye(4) if anchor is None else np.asarray(anchor, dtype=np.float64)
    for i in range(m.shape[0]):  # a chain is sequential by nature; T is a few thousand at most
        out[i + 1] = out[i] @ m[i]
    out[1:, :3, :3] = orthonormalize(out[1:, :3, :3])
    return out


def rotation_angle_deg(rot) -> float:
    """Angle (deg) of a (3, 3) rotation about its axis."""
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(rot, dtype=np.float64)) - 1.0) / 2.0, -1.0, 1.0))))


def total_angle_deg(params) -> float:
    """Rotation angle (deg) from the first to the last frame of (T-1, 6) inter-frame motions.

    It does not depend on the frame the rotations are expressed in: an orientation sensor on the
    probe (an IMU) or a stepper's dial gives it without an image-to-sensor calibration, because
    ``angle(C^-1 R C) = angle(R)``."""
    return rotation_angle_deg(integrate(params)[-1, :3, :3])


def scale_tilt_to_angle(params, angle_deg: float, *, tol_deg: float = 1e-4) -> tuple[np.ndarray, float]:
    """Scale the tilt (``ax``, rotation about the lateral axis) of an estimated motion so that
    the sweep turns by ``angle_deg`` from its first to its last frame.

    For a sensorless sweep the tilt's total is the number the images pin down worst (tilt and
    elevational translation look alike in the speckle, docs/evaluation.md, "Where the drift comes
    from"), while a stepper's dial or an orientation sensor gives it directly. The shape of the
    tilt along the sweep, and every other DOF, stay as estimated.

    Args:
        params: (T-1, 6) inter-frame motion [mm, deg].
        angle_deg: the sweep's whole rotation, degrees (>= 0).

    Returns:
        (scaled params, the factor applied to ``ax``).

    Raises:
        GeometryError: the estimate has (almost) no tilt to scale, or no factor reaches the angle
            (the other rotations alone turn the sweep further).
    """
    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 6 or len(p) == 0:
        raise GeometryError(f"params must be (T-1, 6) with T >= 2, got {p.shape}")
    target = float(angle_deg)
    if not (np.isfinite(target) and 0.0 <= target < 180.0):
        raise GeometryError(f"the sweep angle must be in [0, 180) degrees, got {angle_deg!r}")
    tilt = float(np.abs(p[:, 3].sum()))
    if tilt < 0.5:
        raise GeometryError(f"the estimated motion tilts by only {tilt:.2f} degrees in all (the sum of ax): there is "
                            "no tilt to scale to a given sweep angle")

    def angle(k):
        q = p.copy()
        q[:, 3] *= k
        return total_angle_deg(q)

    lo, hi = 0.0, max(2.0, 2.0 * target / max(angle(1.0), 1e-6))
    if angle(lo) > target + tol_deg:
        raise GeometryError(f"the estimate's other rotations alone turn the sweep by {angle(lo):.1f} degrees, more than "
                            f"the given {target:.1f}: no scale of its tilt gives that angle")
    while angle(hi) < target and hi < 1e3:
        hi *= 2.0
    if angle(hi) < target:
        raise GeometryError(f"no scale of the estimated tilt up to {hi:.0f}x turns the sweep by {target:.1f} degrees")
    k = 0.5 * (lo + hi)
    for _ in range(200):  # bisection: the angle grows with the factor for a sweep whose tilt dominates
        k = 0.5 * (lo + hi)
        a = angle(k)
        if abs(a - target) < tol_deg or hi - lo < 1e-12:
            break
        if a < target:
            lo = k
        else:
            hi = k
    out = p.copy()
    out[:, 3] *= k
    return out, float(k)


def segment_mean(params, n_frames: int) -> np.ndarray:
    """Paper eq. 1: the label of a segment of N frames is the mean of its N-1 gap parameters.

    Args:
        params: (T-1, 6) inter-frame motion parameters [mm, deg].
        n_frames: N, frames per segment (>= 2).

    Returns:
        (T-N+1, 6): row k is the mean over gaps k .. k+N-2 (segment of frames k .. k+N-1).
    """
    p = np.asarray(params, dtype=np.float64)
    g = n_frames - 1
    if n_frames < 2:
        raise GeometryError(f"a segment needs N >= 2 frames, got {n_frames}")
    if p.ndim != 2 or p.shape[1] != 6 or p.shape[0] < g:
        raise GeometryError(f"need (>= {g}, 6) gap parameters for N = {n_frames}, got {p.shape}")
    c = np.concatenate([np.zeros((1, 6)), np.cumsum(p, axis=0)])
    return (c[g:] - c[:-g]) / g


def orthonormalize(rot) -> np.ndarray:
    """Nearest rotation matrix (SVD, det +1) of (*, 3, 3)."""
    r = np.asarray(rot, dtype=np.float64)
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, -1] *= d[..., None]
    return u @ vt


def quaternion_from_matrix(rot) -> np.ndarray:
    """(*, 3, 3) rotations -> (*, 4) unit quaternions (w, x, y, z), w >= 0."""
    r = np.asarray(rot, dtype=np.float64)
    k = np.empty(r.shape[:-2] + (4, 4))
    # Bar-Itzhack: the quaternion is the top eigenvector of a symmetric 4x4 (robust at 180 deg).
    rxx, rxy, rxz = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    ryx, ryy, ryz = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    rzx, rzy, rzz = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    k[..., 0, 0] = rxx + ryy + rzz
    k[..., 0, 1] = k[..., 1, 0] = rzy - ryz
    k[..., 0, 2] = k[..., 2, 0] = rxz - rzx
    k[..., 0, 3] = k[..., 3, 0] = ryx - rxy
    k[..., 1, 1] = rxx - ryy - rzz
    k[..., 1, 2] = k[..., 2, 1] = rxy + ryx
    k[..., 1, 3] = k[..., 3, 1] = rxz + rzx
    k[..., 2, 2] = ryy - rxx - rzz
    k[..., 2, 3] = k[..., 3, 2] = ryz + rzy
    k[..., 3, 3] = rzz - rxx - ryy
    _, vec = np.linalg.eigh(k / 3.0)
    q = vec[..., :, -1]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_from_quaternion(q) -> np.ndarray:
    """(*, 4) quaternions (w, x, y, z), normalised here -> (*, 3, 3) rotations."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def average_rigid(mats, weights=None, axis: int = 0) -> np.ndarray:
    """Average several estimates of one rigid motion on SE(3).

    The rotation is the weighted quaternion mean (Markley et al. 2007: the top
    eigenvector of ``sum w q q^T``, sign-invariant and exact for identical inputs);
    the translation is the weighted arithmetic mean. Not an average of raw matrices
    nor of Euler angles.

    Args:
        mats: (K, 4, 4) estimates (or a batch with the estimates along ``axis``).
        weights: optional (K,) non-negative weights.

    Returns:
        (4, 4) rigid transform (or the batch without ``axis``).
    """
    m = np.moveaxis(np.asarray(mats, dtype=np.float64), axis, -3)
    kdim = m.shape[-3]
    if kdim < 1:
        raise GeometryError("average_rigid needs at least one transform")
    w = np.ones(kdim) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (kdim,) or (w < 0).any() or w.sum() <= 0:
        raise GeometryError(f"weights must be {kdim} non-negative values with a positive sum")
    w = w / w.sum()
    q = quaternion_from_matrix(m[..., :3, :3])  # (..., K, 4)
    acc = np.einsum("k,...ki,...kj->...ij", w, q, q)
    _, vec = np.linalg.eigh(acc)
    out = np.zeros(m.shape[:-3] + (4, 4))
    out[..., :3, :3] = matrix_from_quaternion(vec[..., :, -1])
    out[..., :3, 3] = np.einsum("k,...ki->...i", w, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
