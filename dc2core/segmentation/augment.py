"""Training augmentation for ultrasound frames: parameters sampled apart from their application.

Realistic variations only: a left-right (lateral) flip, a small zoom and shift of the anatomy,
overall gain, a linear gain ramp with depth (TGC), a gamma change and a little additive noise.
No depth (up-down) flip: the probe face is always at the top of the frame. The same
parameters apply to every neighbour channel of a sample, so their temporal relation stays.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AugmentConfig:
    flip_lr: float = 0.5          # probability of a lateral flip
    p_affine: float = 0.7         # probability of a zoom + shift
    zoom: float = 0.10            # zoom factor in [1 - zoom, 1 + zoom]
    shift: float = 0.08           # shift as a fraction of the half-width, each axis
    gain_sd: float = 0.25         # log-gain standard deviation
    ramp: float = 0.5             # gain ramp with depth in [1 - ramp/2, 1 + ramp/2] over the frame
    gamma: float = 0.3            # log-gamma in [-gamma, gamma]
    noise: float = 0.05           # additive noise sd up to this (normalised intensity)


def sample_augment(cfg: AugmentConfig, batch: int, generator) -> dict:
    """Random parameters for ``batch`` samples, drawn from a ``torch.Generator``."""
    import torch

    u = lambda *s: torch.rand(*s, generator=generator)  # noqa: E731
    n = lambda *s: torch.randn(*s, generator=generator)  # noqa: E731
    affine = u(batch) < cfg.p_affine
    return {
        "flip": u(batch) < cfg.flip_lr,
        "zoom": torch.where(affine, 1 + cfg.zoom * (2 * u(batch) - 1), torch.ones(batch)),
        "shift": torch.where(affine[:, None], cfg.shift * (2 * u(batch, 2) - 1), torch.zeros(batch, 2)),
        "gain": torch.exp(cfg.gain_sd * n(batch)),
        "ramp": cfg.ramp * (2 * u(batch) - 1),
        "gamma": torch.exp(cfg.gamma * (2 * u(batch) - 1)),
        "noise": cfg.noise * u(batch),
        "seed": int(torch.randint(0, 2**31 - 1, (1,), generator=generator)),
    }


def apply_augment(x, y, params: dict, *, clip: float):
    """Apply ``params`` to x (B, C, S, S) normalised frames and y (B, 1, S, S) float masks."""
    import torch
    import torch.nn.functional as F

    b, c, s, _ = x.shape
    flip = params["flip"]
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    y = torch.where(flip[:, None, None, None], y.flip(-1), y)
    zoom, shift = params["zoom"], params["shift"]
    if bool((zoom != 1).any() or (shift != 0).any()):
        theta = torch.zeros(b, 2, 3)
        theta[:, 0, 0] = 1 / zoom
        theta[:, 1, 1] = 1 / zoom
        theta[:, :, 2] = shift
        grid = F.affine_grid(theta, (b, c, s, s), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        y = (F.grid_sample(y, grid, mode="bilinear", padding_mode="zeros", align_corners=False) >= 0.5).float()
    depth = (torch.arange(s, dtype=x.dtype) / max(s - 1, 1) - 0.5)[None, None, :, None]
    x = x * params["gain"][:, None, None, None] * (1 + params["ramp"][:, None, None, None] * depth)
    x = x.clamp(0, clip)
    x = clip * (x / clip) ** params["gamma"][:, None, None, None]
    g = torch.Generator().manual_seed(params["seed"])
    x = x + params["noise"][:, None, None, None] * torch.randn(x.shape, generator=g)
    return x.clamp(0, clip), y
