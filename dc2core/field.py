"""The imaging field (the fan) of a sweep: the one detector used by preprocessing and compounding.

:func:`detect_field` is called by :func:`dc2core.preprocess.fit_preprocess` (the network's ROI)
and by :func:`dc2core.compounding.compound` / :func:`~dc2core.compounding.grid_for_sweep` (the
pixels that are pasted), so the network and the compounder see the same fan. A sweep that
carries ``sweep.field`` (simulated sweeps do) uses that instead.
"""
from __future__ import annotations

import numpy as np

from .errors import SweepError

__all__ = ["detect_field", "MIN_OVERLAY_PIXELS", "MAX_OVERLAY_FRACTION", "MERGE_FRACTION"]

#: A static piece smaller than this (pixels) is not taken for an overlay: in a short, slowly
#: changing sweep a few image pixels can be constant by chance.
MIN_OVERLAY_PIXELS = 5
#: A static piece larger than this fraction of the frame is image, not an overlay (a noise-free
#: rendering's flat background, or a sweep whose frames are identical there).
MAX_OVERLAY_FRACTION = 0.05
#: Pieces of image closer than this fraction of the frame's larger side belong to one fan (an
#: echo-poor field, e.g. water, shows as separate echoes).
MERGE_FRACTION = 0.05

_CHUNK = 64  # frames per pass of the running max / min (bounded temporary memory)
_EIGHT = np.ones((3, 3), dtype=bool)


def _peak_and_trough(frames: np.ndarray, path) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel max and min over all frames, in the frames' dtype."""
    peak = frames[:_CHUNK].max(axis=0)
    trough = frames[:_CHUNK].min(axis=0)
    for start in range(_CHUNK, frames.shape[0], _CHUNK):
        chunk = frames[start:start + _CHUNK]
        np.maximum(peak, chunk.max(axis=0), out=peak)
        np.minimum(trough, chunk.min(axis=0), out=trough)
    if peak.dtype.kind == "f" and not (np.isfinite(peak).all() and np.isfinite(trough).all()):
        raise SweepError("frames contain NaN or infinite values; expected finite B-mode intensities", path=path)
    return peak, trough


def _static_marks(static: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(marks, overlays): the 8-connected pieces of ``static`` up to ``MAX_OVERLAY_FRACTION`` of
    the frame, and those of them with at least ``MIN_OVERLAY_PIXELS`` pixels."""
    from scipy import ndimage

    lab, n = ndimage.label(static, structure=_EIGHT)
    if n == 0:
        return static, static
    sizes = np.bincount(lab.ravel())
    mark = sizes <= MAX_OVERLAY_FRACTION * static.size
    mark[0] = False
    return mark[lab], (mark & (sizes >= MIN_OVERLAY_PIXELS))[lab]


def _close(mask: np.ndarray) -> np.ndarray:
    """3x3 binary closing; the frame's edge is replicated, so a fan touching it is not eroded."""
    from scipy import ndimage

    padded = np.pad(mask, 2, mode="edge")
    return ndimage.binary_closing(padded, structure=_EIGHT)[2:-2, 2:-2]


def _fill_columns(mask: np.ndarray) -> np.ndarray:
    """Each column filled between its first and last True pixel (this fills every hole too)."""
    below_first = np.logical_or.accumulate(mask, axis=0)
    above_last = np.logical_or.accumulate(mask[::-1], axis=0)[::-1]
    return below_first & above_last


def detect_field(frames: np.ndarray, *, threshold: float = 2.0, path=None) -> np.ndarray:
    """(T, H, W) frames -> (H, W) bool imaging field (the fan), without screen overlays.

    Definition (frames on the 0..255 B-mode scale, uint8 or float; every frame is used):

    1. *image* pixels: brighter than ``threshold`` in at least one frame; *varying* pixels:
       image pixels whose value is not the same in every frame;
    2. *static marks*: when some pixel varies, the 8-connected pieces of image pixels that
       never change, up to ``MAX_OVERLAY_FRACTION`` (5 %) of the frame (on-screen text, scale
       bars, logos, the probe marker: they do not move with the anatomy). Larger static areas
       are image (a noise-free rendering); a sweep in which nothing varies (one frame,
       identical frames) has no marks;
    3. the image pixels that are not marks, closed with a 3x3 square (one-pixel gaps), are
       grouped: pieces less than ``MERGE_FRACTION`` (5 %) of the frame's larger side apart
       join one group. The group holding the most varying pixels (the largest when nothing
       varies) is the fan; pieces beside it (text, bars, specks) drop out;
    4. each column of the group is filled between its first and last pixel. This puts back
       dark speckle, black structures and water inside the fan (every hole, and the gaps
       between the group's pieces), since a B-mode field with the probe face at the top or
       bottom of the frame (sector, curved or linear; every PLUS orientation) meets each
       column in one interval;
    5. last, the marks of at least ``MIN_OVERLAY_PIXELS`` (5) pixels (the *overlays*; smaller
       ones can be image pixels constant by chance in a short sweep), dilated by one pixel
       (their anti-aliased edges), are removed, so an overlay drawn *inside* the fan is
       excluded although step 4 filled it.

    The border of a fan whose pixels carry signal comes back exactly (no erosion); black
    outside the fan is never in the field. Limits: a black region that reaches the fan's far
    edge (an acoustic shadow down to the bottom, water above the first echo) is left out, as
    nothing shows where the fan ends there; an overlay that changes (a clock, a frame counter)
    is image.

    Args:
        frames: (T, H, W) array, T >= 1.
        threshold: brightness above which a pixel carries image (0..255 scale).
        path: the sweep's file, named in error messages (``sweep.meta["source"]``).

    Returns:
        (H, W) bool.

    Raises:
        SweepError: frames not (T, H, W), non-finite, all black, or one value everywhere, or
            a fan that overlays cover entirely.
    """
    from scipy import ndimage

    f = np.asarray(frames)
    if f.ndim != 3 or f.shape[0] < 1 or min(f.shape[1:]) < 1:
        raise SweepError(f"frames must be (T, H, W) with T >= 1, got shape {f.shape}", path=path)
    peak, trough = _peak_and_trough(f, path)
    image = peak > threshold
    if not image.any():
        raise SweepError(f"no imaging field: every frame is black (no pixel above {threshold:g} on the "
                         f"0..255 scale in any of the {f.shape[0]} frames)", path=path)
    if peak.max() == trough.min():
        raise SweepError(f"no imaging field: every pixel of every frame is {peak.max().item():g} "
                         "(expected B-mode frames with a fan)", path=path)
    varying = image & (peak != trough)
    if varying.any():
        marks, overlays = _static_marks(image & ~varying)
    else:
        marks = overlays = np.zeros_like(image)
    pieces = _close(image & ~marks)  # never empty: it holds the varying pixels, or all of image
    gap = MERGE_FRACTION * max(image.shape)
    groups, _ = ndimage.label(ndimage.distance_transform_edt(~pieces) <= gap / 2, structure=_EIGHT)
    groups[~pieces] = 0
    score = np.bincount(groups.ravel(), weights=(varying if varying.any() else pieces).ravel())
    score[0] = -1.0
    fan = _fill_columns(groups == int(np.argmax(score)))
    field = fan & ~ndimage.binary_dilation(overlays, structure=_EIGHT)
    if not field.any():
        raise SweepError("no imaging field: the fan is covered by static overlays", path=path)
    return field
