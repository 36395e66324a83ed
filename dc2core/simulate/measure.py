"""Measurements of the simulator's realism (used by tests and benchmarks/simulator_realism.py).

- :func:`envelope_snr`: mean/std of the envelope (before log compression) in windows of a
  homogeneous, fully developed speckle region. Rayleigh statistics give 1.91.
- :func:`elevational_decorrelation`: correlation of the envelope between a frame and the
  same frame moved out of plane by ``d`` mm, per depth band.
- :func:`motion_statistics`: mean/std of the inter-frame motion of each DOF.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import poses_to_params
from .probe import ProbeConfig

RAYLEIGH_SNR = float(np.sqrt(np.pi / (4 - np.pi)))  # 1.913


def _rest_pose(probe: ProbeConfig) -> np.ndarray:
    m = np.eye(4)
    m[1, 3] = -probe.radius_mm
    return m


def _homogeneous(seed, probe, poses, height, width):
    from .case import simulate_sweep

    return simulate_sweep(seed, n_frames=len(poses), probe=probe, height=height, width=width, homogeneous=True,
                          noise=False, keep_envelope=True, poses=poses)


def _windows(beam, r_lo, r_hi, n_r, half_angle, n_t):
    """Index windows (slices) tiling [r_lo, r_hi] x [-half_angle, half_angle] of the beam grid."""
    edges_r = np.linspace(r_lo, r_hi, n_r + 1)
    edges_t = np.linspace(-half_angle, half_angle, n_t + 1)
    out = []
    for a, b in zip(edges_r[:-1], edges_r[1:]):
        ir = np.flatnonzero((beam.r >= a) & (beam.r < b))
        for c, d in zip(edges_t[:-1], edges_t[1:]):
            it = np.flatnonzero((beam.theta >= c) & (beam.theta < d))
            if ir.size > 2 and it.size > 2:
                out.append((slice(ir[0], ir[-1] + 1), slice(it[0], it[-1] + 1), 0.5 * (a + b)))
    return out


@dataclass(frozen=True)
class SNRResult:
    mean: float          # mean over windows of mean/std
    std: float           # spread over windows
    n_windows: int


def envelope_snr(probe: ProbeConfig | None = None, *, seed: int = 0, height: int = 480, width: int = 640) -> SNRResult:
    """Envelope mean/std in 5 mm x (fan/8) windows of a homogeneous tissue (no noise)."""
    probe = probe or ProbeConfig()
    sw = _homogeneous(seed, probe, _rest_pose(probe)[None], height, width)
    env, beam = sw.meta["envelope"][0], sw.meta["beam"]
    r0 = probe.radius_mm + 3
    r1 = probe.radius_mm + probe.depth_mm - 3
    n_r = max(int((r1 - r0) // 5), 1)
    half = np.radians(probe.fan_angle_deg) / 2 * 0.9
    vals = []
    for sr, st, _ in _windows(beam, r0, r1, n_r, half, 8):
        e = env[sr, st]
        vals.append(e.mean() / e.std())
    vals = np.array(vals)
    return SNRResult(mean=float(vals.mean()), std=float(vals.std()), n_windows=len(vals))


@dataclass(frozen=True)
class Decorrelation:
    distances_mm: np.ndarray     # (K,)
    depths_mm: np.ndarray        # (B,) centre of each depth band, below the surface
    correlation: np.ndarray      # (B, K) envelope correlation coefficient
    half_distance_mm: np.ndarray # (B,) distance where the correlation falls to 0.5 (interpolated)


def elevational_decorrelation(probe: ProbeConfig | None = None, *, distances_mm=None, n_bands: int = 5,
                              seed: int = 0, height: int = 480, width: int = 640) -> Decorrelation:
    """Envelope correlation between a frame and copies moved along elevation by each distance."""
    probe = probe or ProbeConfig()
    d = np.asarray(distances_mm if distances_mm is not None else np.linspace(0, 3, 13), dtype=np.float64)
    base = _rest_pose(probe)
    poses = np.stack([base.copy() for _ in d])
    poses[:, 2, 3] = d
    sw = _homogeneous(seed, probe, poses, height, width)
    env, beam = sw.meta["envelope"], sw.meta["beam"]
    r0, r1 = probe.radius_mm + 2, probe.radius_mm + probe.depth_mm - 2
    half = np.radians(probe.fan_angle_deg) / 2 * 0.9
    rows, depths = [], []
    for sr, st, rc in _windows(beam, r0, r1, n_bands, half, 1):
        a = env[0, sr, st].ravel()
        a = (a - a.mean()) / a.std()
        cc = []
        for k in range(len(d)):
            b = env[k, sr, st].ravel()
            cc.append(float(np.mean(a * (b - b.mean()) / b.std())))
        rows.append(cc)
        depths.append(rc - probe.radius_mm)
    corr = np.array(rows)
    half_d = np.array([_crossing(d, c, 0.5) for c in corr])
    return Decorrelation(distances_mm=d, depths_mm=np.array(depths), correlation=corr, half_distance_mm=half_d)


def _crossing(x, y, level):
    below = np.flatnonzero(y < level)
    if below.size == 0:
        return float("nan")
    k = below[0]
    if k == 0:
        return float(x[0])
    return float(x[k - 1] + (y[k - 1] - level) / (y[k - 1] - y[k]) * (x[k] - x[k - 1]))


def motion_statistics(poses_list) -> dict:
    """Per-DOF mean and std (mm, deg) of the inter-frame motions of several sweeps pooled,
    plus the mean over sweeps of each sweep's mean |motion|."""
    params = np.concatenate([poses_to_params(p) for p in poses_list])
    names = ("tx", "ty", "tz", "ax", "ay", "az")
    return {n: {"mean": float(params[:, k].mean()), "std": float(params[:, k].std()),
                "mean_abs": float(np.abs(params[:, k]).mean())} for k, n in enumerate(names)}
