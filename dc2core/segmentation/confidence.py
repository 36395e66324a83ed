"""How sure the segmentation network was: per-frame and whole-sweep confidence from its probabilities.

A network that found the gland gives probabilities near 0 or 1 (a clear margin) in a run of
consecutive frames; one that did not gives a few scattered, hesitant blobs. With ``p`` the
per-pixel probability:

- ``margin``: mean of ``|2 p - 1|`` over the pixels the network calls prostate (``p >= 0.5``), in
  [0, 1]; per frame (None where no gland) and over the sweep;
- ``frames_with_gland_fraction``: frames with at least :data:`MIN_GLAND_PIXELS` prostate pixels;
- ``gland_runs``: separate runs of such frames (a gland is one run along a sweep);
- ``mean_entropy_bits``: mean binary entropy of ``p`` inside the predicted gland.

And whether the sweep imaged the whole gland (:func:`coverage`, report.json's
``segmentation.coverage``, for predicted and given masks alike), which no confidence shows: a sure
segmentation of part of a gland is still part of it.

- ``end_area_ratio`` [first, last]: the gland's cross-section over the first and the last
  :data:`END_FRAMES` frames, over its largest (the mean over :data:`END_FRAMES` consecutive
  frames). A sweep that covers the gland starts and ends outside it: near 0. Near 1, the sweep
  began or stopped in the gland's middle. For an ellipsoid cut at a cross-section of ratio ``r``
  of the largest, the part beyond the cut is ``h^2 (3 - h) / 4`` of its volume, with
  ``h = 1 - sqrt(1 - r)`` (:func:`cap_fraction`).
- ``field_edge_fraction``: with the imaging field given, the share of the gland's outline
  (pixels on its border, over the sweep) that lies on the field's edge: the gland runs out of
  the image sideways or below. 0 for a gland inside the field.
"""
from __future__ import annotations

import numpy as np

__all__ = ["segmentation_confidence", "coverage", "cap_fraction", "imaging_field", "MIN_GLAND_PIXELS", "END_FRAMES"]

#: A frame "has a gland" when at least this many pixels reach p >= 0.5.
MIN_GLAND_PIXELS = 20
#: The ends of a sweep for :func:`coverage`: its first and its last this many frames.
END_FRAMES = 3
#: :func:`coverage` works on masks of at most about this many pixels a side (larger ones are subsampled).
MAX_COVERAGE_SIDE = 160


def cap_fraction(ratio: float) -> float:
    """The part of an ellipsoid's volume beyond a cut across its long axis whose cross-section is
    ``ratio`` of the largest: ``h^2 (3 - h) / 4`` with the cap's height ``h = 1 - sqrt(1 - ratio)``
    semi-axes (0 at a ratio of 0, a half at 1)."""
    r = min(max(float(ratio), 0.0), 1.0)
    h = 1.0 - np.sqrt(1.0 - r)
    return float(h * h * (3.0 - h) / 4.0)


def imaging_field(sweep):
    """The sweep's (H, W) bool imaging field: ``sweep.field`` where it carries one, else the
    compounder's :func:`dc2core.field.detect_field` of its frames (None if that fails)."""
    if getattr(sweep, "field", None) is not None:
        return np.asarray(sweep.field, dtype=bool)
    from ..errors import DC2Error
    from ..field import detect_field

    try:
        return detect_field(sweep.frames)
    except DC2Error:
        return None


def coverage(gland: np.ndarray, field=None, *, largest: bool = True) -> dict:
    """Whether the sweep imaged the whole gland, from the (T, h, w) masks of the gland (bool, or
    nonzero = gland; any resolution; ``field`` (H, W) bool is resized to it): ``end_area_ratio`` and
    ``field_edge_fraction`` of the module docstring (None where nothing tells: no gland, no field),
    of the largest connected blob of the masks stacked along the sweep (of all of them with
    ``largest=False``, for given outlines)."""
    from scipy import ndimage

    from ..compounding.morphology import largest26
    from .frames import resize_frames

    g = np.asarray(gland)
    t = g.shape[0]
    step = max(1, -(-max(g.shape[1:]) // MAX_COVERAGE_SIDE))
    if step > 1:  # full-resolution masks (given outlines): every step-th pixel is plenty here
        g = g[:, ::step, ::step]
    g = g.astype(bool)  # any nonzero label is gland (after the subsampling: no full-size copy)
    if field is not None:
        f = resize_frames(np.asarray(field, dtype=np.float32)[None], g.shape[1:], nearest=True)[0] > 0.5
        g = g & f[None]
    # the gland is the largest connected blob of the (frames, rows, columns) stack, as the
    # labelmap keeps the largest component: a stray blob in the first frames is not the gland.
    # Given outlines (``largest=False``) are taken whole: drawn on every k-th frame they are
    # separate blobs, and what a user drew is not a stray blob
    if largest:
        g = largest26(g)
    area = g.reshape(t, -1).sum(axis=1).astype(np.float64)
    k = max(1, min(END_FRAMES, t))
    run = np.convolve(area, np.ones(k) / k, mode="valid")
    top = float(run.max()) if run.size else 0.0
    ends = None if top < MIN_GLAND_PIXELS else [float(area[:k].mean() / top), float(area[-k:].mean() / top)]
    edge_frac = None
    if field is not None and area.sum() > 0:
        # border pixels: those the 3 x 3 erosion removes (outside the array counts as outside, so
        # the image's own border is the field's edge too); the field's edge widened by a pixel
        square = np.ones((3, 3), bool)
        ring = ndimage.binary_dilation(f & ~ndimage.binary_erosion(f, structure=square), structure=square)
        border = g & ~ndimage.binary_erosion(g, structure=square[None])  # per frame
        border[area < MIN_GLAND_PIXELS] = False
        outline = int(border.sum())
        edge_frac = float((border & ring[None]).sum() / outline) if outline else None
    return {"end_area_ratio": ends, "field_edge_fraction": edge_frac}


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
