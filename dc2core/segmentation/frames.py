"""Turning a sweep's frames into network input, and network output back into frame geometry.

The same functions serve training and inference, so normalisation cannot drift apart:

1. ``normalise_frames``: frames / ``sweep_scale`` (the sweep's p-th percentile inside the field), clipped.
2. ``resize_frames``: (T, H, W) -> (T, S, S) (area interpolation when shrinking).
3. ``neighbour_windows``: (T, S, S) -> (B, 2k+1, S, S) stacks t-k .. t+k, edges replicated.
4. ``resize_back``: (T, S, S) probabilities -> (T, H, W) bilinear, the original geometry.
"""
from __future__ import annotations

import numpy as np

from .model import SegConfig


def sweep_scale(frames: np.ndarray, cfg: SegConfig, field: np.ndarray | None = None) -> float:
    """The sweep's ``cfg.percentile``-th intensity percentile inside ``field`` (all pixels if None)."""
    f = np.asarray(frames)
    inside = f[:, field] if field is not None and field.any() else f.reshape(f.shape[0], -1)
    step = max(1, inside.size // 2_000_000)  # a percentile of a subsample is enough
    return float(np.percentile(inside.reshape(-1)[::step], cfg.percentile))


def normalise_frames(frames: np.ndarray, cfg: SegConfig, field: np.ndarray | None = None, *,
                     scale: float | None = None) -> np.ndarray:
    """(T, H, W) intensities -> (T, H, W) float32 in [0, cfg.clip]: frames / scale, clipped.

    ``scale`` defaults to :func:`sweep_scale` (whole sweep, inside ``field``); a blank sweep
    gives zeros.
    """
    f = np.asarray(frames, dtype=np.float32)
    scale = sweep_scale(frames, cfg, field) if scale is None else scale
    if not np.isfinite(scale) or scale <= 0:
        return np.zeros_like(f)
    return np.clip(f / scale, 0.0, cfg.clip).astype(np.float32)


def resize_frames(frames: np.ndarray, size: int | tuple[int, int], *, nearest: bool = False) -> np.ndarray:
    """(T, H, W) -> (T, h, w) float32; ``size`` is S (square) or (h, w)."""
    import cv2

    h, w = (size, size) if np.isscalar(size) else size
    t, H, W = frames.shape
    if (H, W) == (h, w):
        return np.asarray(frames, dtype=np.float32).copy()
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if (h < H and w < W) else cv2.INTER_LINEAR
    out = np.empty((t, h, w), dtype=np.float32)
    for i in range(t):
        out[i] = cv2.resize(np.asarray(frames[i], dtype=np.float32), (int(w), int(h)), interpolation=interp)
    return out


def resize_masks(masks: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W) {0,1} -> (T, S, S) uint8: area-weighted fraction thresholded at 0.5."""
    return (resize_frames(masks.astype(np.float32), size) >= 0.5).astype(np.uint8)


def neighbour_windows(x: np.ndarray, index: np.ndarray, context: int) -> np.ndarray:
    """(T, S, S) frames, (B,) indices -> (B, 2*context+1, S, S): frames t-context .. t+context.

    Indices beyond the sweep's ends are clamped (the first/last frame repeats).
    """
    index = np.asarray(index, dtype=np.int64)
    offsets = np.arange(-context, context + 1)
    idx = np.clip(index[:, None] + offsets[None, :], 0, x.shape[0] - 1)
    return x[idx]


def resize_back(probs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(T, S, S) probabilities -> (T, H, W) float32 in [0, 1] (bilinear)."""
    import cv2

    H, W = shape
    t = probs.shape[0]
    out = np.empty((t, H, W), dtype=np.float32)
    for i in range(t):
        out[i] = cv2.resize(probs[i].astype(np.float32), (int(W), int(H)), interpolation=cv2.INTER_LINEAR)
    return np.clip(out, 0.0, 1.0, out=out)
