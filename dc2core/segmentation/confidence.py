"""How sure the segmentation network was: per-frame and whole-sweep confidence from its probabilities.

A network that found the gland gives probabilities near 0 or 1 (a clear margin) in a run of
consecutive frames; one that did not gives a few scattered, hesitant blobs. With ``p`` the
per-pixel probability:

- ``margin``: mean of ``|2 p - 1|`` over the pixels the network calls prostate (``p >= 0.5``), in
  [0, 1]; per frame (None where no gland) and over the sweep;
- ``frames_with_gland_fraction``: frames with at least :data:`MIN_GLAND_PIXELS` prostate pixels;
- ``gland_runs``: separate runs of such frames (a gland is one run along a sweep);
- ``mean_entropy_bits``: mean binary entropy of ``p`` inside the predicted gland.
"""
from __future__ import annotations

import numpy as np

__all__ = ["segmentation_confidence", "MIN_GLAND_PIXELS"]

#: A frame "has a gland" when at least this many pixels reach p >= 0.5.
MIN_GLAND_PIXELS = 20


def segmentation_confidence(probs: np.ndarray) -> dict:
    """(T, H, W) float probabilities in [0, 1] -> the confidence figures of the module docstring."""
    p = np.asarray(probs, dtype=np.float32)
    t = p.shape[0]
    gland = p >= 0.5
    counts = gland.reshape(t, -1).sum(axis=1)
    found = counts >= MIN_GLAND_PIXELS
    margin_sum = np.where(gland, np.abs(2 * p - 1), 0).reshape(t, -1).sum(axis=1)
    per_frame = [float(m / c) if f else None for m, c, f in zip(margin_sum, counts, found)]
    inside = p[gland & found[:, None, None]]
    if inside.size:
        q = np.clip(inside.astype(np.float64), 1e-6, 1 - 1e-6)
        entropy = float((-(q * np.log2(q) + (1 - q) * np.log2(1 - q))).mean())
        margin = float(np.abs(2 * inside - 1).mean())
    else:
        entropy, margin = None, None
    runs = int(np.count_nonzero(np.diff(np.concatenate([[0], found.astype(np.int8)])) == 1))
    return {"margin": margin, "mean_entropy_bits": entropy, "frames_with_gland_fraction": float(found.mean()),
            "gland_runs": runs, "margin_per_frame": per_frame}
