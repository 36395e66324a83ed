"""Compiled (numba) trilinear sampling for the renderer, the same numbers as ``F.grid_sample``.

PyTorch's CPU ``grid_sample`` of a 5D input runs one batch item per thread, so one frame's
sampling used one of the machine's cores. :func:`sample_trilinear` computes the same thing
(bilinear mode, ``align_corners=True``, ``zeros`` or ``border`` padding) over the points in
parallel, with PyTorch's float32 arithmetic in PyTorch's order, so the rendered frames are
bit for bit those of the torch path (tested); ``DC2_SIM_TORCH_SAMPLER=1`` uses the torch path.
"""
from __future__ import annotations

import numba
import numpy as np
from numba import prange

_F1 = np.float32(1.0)
_F2 = np.float32(2.0)
_F0 = np.float32(0.0)


def _jit(**kw):
    def wrap(fn):
        try:
            return numba.njit(cache=True, nogil=True, **kw)(fn)
        except RuntimeError:  # no writable cache location: compile per process instead
            return numba.njit(cache=False, nogil=True, **kw)(fn)
    return wrap


@_jit(parallel=True, error_model="numpy")
def _sample(inp, grid, border, out):
    c_n, d, h, w = inp.shape
    n = grid.shape[0]
    fw, fh, fd = np.float32(w - 1), np.float32(h - 1), np.float32(d - 1)
    chunk = 4096
    for b in prange((n + chunk - 1) // chunk):
        for p in range(b * chunk, min(n, (b + 1) * chunk)):
            # unnormalise (align_corners): ((coord + 1) / 2) * (size - 1), in float32
            ix = ((grid[p, 0] + _F1) / _F2) * fw
            iy = ((grid[p, 1] + _F1) / _F2) * fh
            iz = ((grid[p, 2] + _F1) / _F2) * fd
            if border:
                ix = min(fw, max(ix, _F0))
                iy = min(fh, max(iy, _F0))
                iz = min(fd, max(iz, _F0))
            x0 = np.float32(np.floor(ix))
            y0 = np.float32(np.floor(iy))
            z0 = np.float32(np.floor(iz))
            x1, y1, z1 = x0 + _F1, y0 + _F1, z0 + _F1
            tnw = (x1 - ix) * (y1 - iy) * (z1 - iz)
            tne = (ix - x0) * (y1 - iy) * (z1 - iz)
            tsw = (x1 - ix) * (iy - y0) * (z1 - iz)
            tse = (ix - x0) * (iy - y0) * (z1 - iz)
            bnw = (x1 - ix) * (y1 - iy) * (iz - z0)
            bne = (ix - x0) * (y1 - iy) * (iz - z0)
            bsw = (x1 - ix) * (iy - y0) * (iz - z0)
            bse = (ix - x0) * (iy - y0) * (iz - z0)
            # out-of-range or NaN coordinates: corners outside contribute nothing, as in torch
            vx0 = 0 <= x0 < w
            vx1 = 0 <= x1 < w
            vy0 = 0 <= y0 < h
            vy1 = 0 <= y1 < h
            vz0 = 0 <= z0 < d
            vz1 = 0 <= z1 < d
            jx0, jy0, jz0 = (int(x0) if vx0 else 0), (int(y0) if vy0 else 0), (int(z0) if vz0 else 0)
            jx1, jy1, jz1 = (int(x1) if vx1 else 0), (int(y1) if vy1 else 0), (int(z1) if vz1 else 0)
            for c in range(c_n):
                acc = _F0
                if vz0 and vy0 and vx0:
                    acc += inp[c, jz0, jy0, jx0] * tnw
                if vz0 and vy0 and vx1:
                    acc += inp[c, jz0, jy0, jx1] * tne
                if vz0 and vy1 and vx0:
                    acc += inp[c, jz0, jy1, jx0] * tsw
                if vz0 and vy1 and vx1:
                    acc += inp[c, jz0, jy1, jx1] * tse
                if vz1 and vy0 and vx0:
                    acc += inp[c, jz1, jy0, jx0] * bnw
                if vz1 and vy0 and vx1:
                    acc += inp[c, jz1, jy0, jx1] * bne
                if vz1 and vy1 and vx0:
                    acc += inp[c, jz1, jy1, jx0] * bsw
                if vz1 and vy1 and vx1:
                    acc += inp[c, jz1, jy1, jx1] * bse
                out[c, p] = acc


def sample_trilinear(inp: np.ndarray, grid: np.ndarray, *, border: bool) -> np.ndarray:
    """(C, D, H, W) float32 volume, (P, 3) float32 grid_sample coordinates (x, y, z in [-1, 1])
    -> (C, P) float32 trilinear samples; outside: zeros, or the border value with ``border``."""
    inp = np.ascontiguousarray(inp, dtype=np.float32)
    grid = np.ascontiguousarray(grid, dtype=np.float32)
    out = np.empty((inp.shape[0], grid.shape[0]), np.float32)
    _sample(inp, grid, bool(border), out)
    return out
