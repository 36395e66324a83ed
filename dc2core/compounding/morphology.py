"""3D binary morphology of the segmentation labelmap, in compiled (numba) loops.

The same results as ``scipy.ndimage``'s (checked in tests/test_compound_masks.py), faster:

- :func:`close6`: ``binary_closing`` with the 6-neighbour cross (one iteration; outside the
  array counts as background, scipy's ``border_value=0``), as two compiled passes;
- :func:`fill_holes6`: ``binary_fill_holes`` (default structure): background not 6-connected to
  the array's border becomes foreground; from one labelling of the background;
- :func:`largest26`: the largest 26-connected component (``label`` with a 3x3x3 structure, then
  the first label of the largest size).
"""
from __future__ import annotations

import numpy as np
from numba import prange

from .kernels import _jit

__all__ = ["close6", "fill_holes6", "largest26"]


@_jit(parallel=True)
def _dilate6(src, dst):
    nz, ny, nx = src.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                dst[z, y, x] = (src[z, y, x] or (x > 0 and src[z, y, x - 1]) or (x < nx - 1 and src[z, y, x + 1])
                                or (y > 0 and src[z, y - 1, x]) or (y < ny - 1 and src[z, y + 1, x])
                                or (z > 0 and src[z - 1, y, x]) or (z < nz - 1 and src[z + 1, y, x]))


@_jit(parallel=True)
def _erode6(src, dst):
    nz, ny, nx = src.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                dst[z, y, x] = (src[z, y, x] and x > 0 and src[z, y, x - 1] and x < nx - 1 and src[z, y, x + 1]
                                and y > 0 and src[z, y - 1, x] and y < ny - 1 and src[z, y + 1, x]
                                and z > 0 and src[z - 1, y, x] and z < nz - 1 and src[z + 1, y, x])


def close6(mask: np.ndarray) -> np.ndarray:
    """(nz, ny, nx) bool -> its closing with the 6-neighbour cross (outside = background)."""
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    grown = np.empty_like(mask)
    _dilate6(mask, grown)
    _erode6(grown, mask := np.empty_like(mask))
    return mask


def fill_holes6(mask: np.ndarray) -> np.ndarray:
    """(nz, ny, nx) bool -> mask with every background region not 6-connected to the border
    filled: the background's 6-connected components (``scipy.ndimage.label``, one raster pass
    instead of ``binary_fill_holes``' iterated dilations) that touch no face of the array."""
    from scipy import ndimage

    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    lab, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    faces = np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(),
                            lab[:, :, 0].ravel(), lab[:, :, -1].ravel()])
    inside = np.ones(n + 1, np.bool_)  # per label: a hole (not reaching a face)
    inside[faces] = False
    inside[0] = True  # the foreground
    return inside[lab]


def largest26(mask: np.ndarray) -> np.ndarray:
    """(nz, ny, nx) bool -> its largest 26-connected component (all False when mask is empty)."""
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    if n <= 1:
        return lab > 0
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))
