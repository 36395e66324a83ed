"""Tiny synthetic tracked sweeps for tests and benchmarks (not the simulator).

A random speckle volume (Gaussian-filtered noise, magnitude) is resampled with
``scipy.ndimage.map_coordinates`` on the image planes of a known trajectory, so the true
``frame_to_world`` poses are exact. A sector mask gives the frames a fan.
"""
from __future__ import annotations

import numpy as np

from ..geometry import params_to_matrix
from ..sweep import Sweep


def speckle_volume(shape=(96, 96, 96), *, seed: int = 0, blur: float = 1.0) -> np.ndarray:
    """(nz, ny, nx) float32 speckle-like texture in [0, 1], 1 voxel = 0.5 mm."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    re = ndimage.gaussian_filter(rng.standard_normal(shape), blur)
    im = ndimage.gaussian_filter(rng.standard_normal(shape), blur)
    env = np.hypot(re, im) * ndimage.gaussian_filter(rng.random(shape), 6) * 2
    return (env / np.percentile(env, 99.5)).clip(0, 1).astype(np.float32)


def fan_mask(h: int, w: int) -> np.ndarray:
    """(H, W) bool sector: apex above the top centre, +-35 degrees, top 5% of rows cut."""
    i, j = np.mgrid[0:h, 0:w].astype(np.float64)
    apex = (-0.25 * h, (w - 1) / 2)
    r = np.hypot(i - apex[0], j - apex[1])
    ang = np.degrees(np.arctan2(j - apex[1], i - apex[0]))
    return (np.abs(ang) < 35) & (r > 0.3 * h) & (r < 1.2 * h) & (i >= 0.05 * h)


def random_trajectory(t: int, *, seed: int = 0, speed_mm: float = 0.3, rot_deg: float = 0.3) -> np.ndarray:
    """(T, 4, 4) frame_to_world: a smooth random walk, mostly along elevation (z)."""
    rng = np.random.default_rng(seed)
    base = np.array([0.05, 0.05, speed_mm, rot_deg, rot_deg, rot_deg]) * rng.uniform(0.5, 1.5, 6)
    wobble = np.cumsum(rng.standard_normal((t - 1, 6)) * 0.15, axis=0)
    wobble -= wobble.mean(0)
    p = base * (1 + 0.5 * np.tanh(wobble)) * np.where(rng.random(6) < 0.5, -1, 1) * np.array([1, 1, 0, 1, 1, 1]) \
        + np.array([0, 0, 1, 0, 0, 0]) * base * (1 + 0.5 * np.tanh(wobble))
    poses = np.empty((t, 4, 4))
    poses[0] = np.eye(4)
    mats = params_to_matrix(p)
    for i in range(t - 1):
        poses[i + 1] = poses[i] @ mats[i]
    return poses


def make_tracked_sweep(t: int = 24, h: int = 48, w: int = 48, *, spacing=(0.5, 0.5), seed: int = 0,
                       volume: np.ndarray | None = None, name: str | None = None, **traj) -> Sweep:
    """A :class:`Sweep` of T frames (H, W) uint8 with exact poses, resampled from a speckle volume."""
    from scipy import ndimage

    vol = speckle_volume(seed=seed) if volume is None else volume
    poses = random_trajectory(t, seed=seed + 1000, **traj)
    sx, sy = spacing
    i, j = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([j * sx, i * sy, np.zeros_like(i), np.ones_like(i)], -1).reshape(-1, 4)
    vox = 0.5
    centre = np.array(vol.shape[::-1], dtype=np.float64) * vox / 2 - np.array([w * sx / 2, h * sy / 2, 0.0])
    frames = np.empty((t, h, w), np.uint8)
    fan = fan_mask(h, w)
    for k in range(t):
        world = pts @ poses[k].T
        xyz = (world[:, :3] + centre) / vox  # voxel (x, y, z)
        val = ndimage.map_coordinates(vol, xyz[:, ::-1].T, order=1, mode="reflect").reshape(h, w)
        frames[k] = np.where(fan, 10 + 240 * val, 0).astype(np.uint8)
    return Sweep(frames=frames, spacing=tuple(spacing), poses=poses, name=name or f"synth{seed}",
                 meta={"source": f"synthetic(seed={seed})"})
