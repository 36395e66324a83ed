"""Turning a sweep's frames into network input, and network output back into frame geometry.

The same functions serve training and inference, so normalisation cannot drift apart:

1. ``normalise_frames``: frames / ``sweep_scale`` (the sweep's p-th percentile inside the field), clipped.
2. ``resize_frames``: (T, H, W) -> (T, S, S) (area interpolation when shrinking).
3. ``neighbour_windows``: (T, S, S) -> (B, 2k+1, S, S) stacks t-k*step .. t+k*step (every ``step``
   frames, ``SegConfig.context_step``), edges replicated.
4. ``resize_back``: (T, S, S) probabilities -> (T, H, W) bilinear, the original geometry.

A model whose config has ``texture_mm`` also takes :func:`texture_map` of the centre frame, made
at the frames' native resolution (the texture a 96 x 96 resize averages away) and resized like
the frames; :func:`stack_input` puts the channels together.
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


def neighbour_windows(x: np.ndarray, index: np.ndarray, context: int, step: int = 1) -> np.ndarray:
    """(T, S, S) frames, (B,) indices -> (B, 2*context+1, S, S): frames t-context*step .. t+context*step,
    every ``step`` frames.

    Indices beyond the sweep's ends are clamped (the first/last frame repeats).
    """
    index = np.asarray(index, dtype=np.int64)
    offsets = np.arange(-context, context + 1) * int(step)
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


#: Texture channel: the local spread of ``log(1 + gray level)`` (natural-log units) divided by
#: this, then clipped to [0, SegConfig.clip] (a steady gland reads about 0.2-0.4, a heterogeneous
#: tissue or a boundary 0.5-2 on the simulator's sweeps).
TEXTURE_SCALE = 0.25
#: The texture map is made on a grid of pixels of about this size (mm): frames with finer pixels
#: are area-averaged first, by the whole factor nearest to it (1 for 240 x 320 simulated frames).
TEXTURE_PIXEL_MM = 0.4


def texture_map(frames: np.ndarray, spacing, cfg: SegConfig, field: np.ndarray | None = None, *,
                chunk: int = 64, size: tuple[int, int] | None = None) -> np.ndarray:
    """(T, H, W) frames -> (T, S, S) float32: the tissue texture the network's resize averages away.

    Per frame, at about :data:`TEXTURE_PIXEL_MM` (the frames' own resolution for 240 x 320
    frames): ``L = log(1 + gray level)`` is smoothed by a Gaussian of ``cfg.texture_mm[0]`` mm
    (about a speckle cell: the speckle is averaged out), and the local standard deviation of
    that is taken over a Gaussian window of ``cfg.texture_mm[1]`` mm: how much the tissue's
    echo varies at the scale of its structure. B-mode gray levels are already log-compressed
    echo, so for gray levels well above 1 this is the local spread of the smoothed gray level
    relative to its level (a coefficient of variation): a scale of the gray levels (the
    displayed dynamic range) leaves it unchanged, an offset (the gain) does not. Both filters are
    normalised convolutions inside ``field`` (the fan's edge is not texture; None:
    :func:`dc2core.field.detect_field` of the frames); the result is 0 outside it, divided by
    :data:`TEXTURE_SCALE`, clipped to [0, cfg.clip] and resized to S x S like the frames (to
    ``size`` (h, w) where given: the zoomed pass's grid).

    ``spacing``: (sx, sy) mm per pixel (columns, rows), so the windows are in mm whatever the
    frame size.
    """
    import cv2

    if cfg.texture_mm is None:
        raise ValueError("this model has no texture channel (SegConfig.texture_mm is None)")
    f = np.asarray(frames)
    t, h, w = f.shape
    sx, sy = (float(v) for v in np.ravel(spacing)[:2])
    smooth, window = cfg.texture_mm
    if field is None:
        from ..field import detect_field

        field = detect_field(f)
    inside = np.asarray(field, np.float32) if np.any(field) else np.ones((h, w), np.float32)
    # a working grid of about TEXTURE_PIXEL_MM (a box average far below the smoothing): the
    # same map at a quarter of the cost for 480 x 640 frames of 0.15-0.25 mm pixels
    kx, ky = max(1, round(TEXTURE_PIXEL_MM / sx)), max(1, round(TEXTURE_PIXEL_MM / sy))
    gh, gw = max(1, h // ky), max(1, w // kx)
    shrink = (gh, gw) != (h, w)
    px, py = sx * w / gw, sy * h / gh

    def blur(a, mm):
        return cv2.GaussianBlur(a, (0, 0), sigmaX=max(mm / px, 0.3), sigmaY=max(mm / py, 0.3),
                                borderType=cv2.BORDER_CONSTANT)

    grid = cv2.resize(inside, (gw, gh), interpolation=cv2.INTER_AREA) if shrink else inside
    mask = (grid >= 0.5).astype(np.float32)
    w1 = np.maximum(blur(mask, smooth), 1e-3)
    w2 = np.maximum(blur(mask, window), 1e-3)
    lut = np.log1p(np.arange(256, dtype=np.float32)).reshape(1, 256) if f.dtype == np.uint8 else None
    oh, ow = (cfg.size, cfg.size) if size is None else (int(size[0]), int(size[1]))
    out = np.empty((t, oh, ow), dtype=np.float32)
    for start in range(0, t, chunk):
        part = f[start:start + chunk]
        tex = np.empty((len(part), gh, gw), np.float32)
        for i in range(len(part)):
            if lut is not None:
                log = cv2.LUT(part[i], lut)
            else:
                log = np.log1p(np.maximum(part[i].astype(np.float32), 0.0))
            if shrink:
                log = cv2.resize(log * inside, (gw, gh), interpolation=cv2.INTER_AREA) / np.maximum(grid, 1e-3)
            ls = blur(log * mask, smooth) / w1 * mask
            m1 = blur(ls, window) / w2
            m2 = blur(ls * ls, window) / w2
            tex[i] = np.sqrt(np.maximum(m2 - m1 * m1, 0.0)) * mask
        tex *= 1.0 / TEXTURE_SCALE
        np.clip(tex, 0.0, cfg.clip, out=tex)
        out[start:start + len(part)] = resize_frames(tex, (oh, ow))
    return out


def stack_input(x: np.ndarray, index: np.ndarray, cfg: SegConfig, texture: np.ndarray | None = None) -> np.ndarray:
    """The network's (B, in_channels, S, S) input for frames ``index``: :func:`neighbour_windows`
    of ``x``, then (a model with ``texture_mm``) the frame's own :func:`texture_map` channel."""
    win = neighbour_windows(x, index, cfg.context, cfg.context_step)
    if cfg.texture_mm is None:
        return win
    if texture is None:
        raise ValueError("this model takes a texture channel: give texture_map(...) of the sweep")
    return np.concatenate([win, texture[np.asarray(index, dtype=np.int64)][:, None]], axis=1)
