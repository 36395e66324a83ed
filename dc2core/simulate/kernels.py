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
            # per axis: (weight, valid, index) of the lower and upper neighbour; corner k takes
            # the upper one along x if bit 0 is set, y bit 1, z bit 2: torch's order tnw, tne,
            # tsw, tse, bnw, bne, bsw, bse, each weight the product x * y * z as torch forms it.
            # Corners outside (or NaN coordinates) contribute nothing, as in torch.
            wx = (x1 - ix, ix - x0)
            wy = (y1 - iy, iy - y0)
            wz = (z1 - iz, iz - z0)
            vx = (0 <= x0 < w, 0 <= x1 < w)
            vy = (0 <= y0 < h, 0 <= y1 < h)
            vz = (0 <= z0 < d, 0 <= z1 < d)
            jx = (int(x0) if vx[0] else 0, int(x1) if vx[1] else 0)
            jy = (int(y0) if vy[0] else 0, int(y1) if vy[1] else 0)
            jz = (int(z0) if vz[0] else 0, int(z1) if vz[1] else 0)
            for c in range(c_n):
                out[c, p] = _F0
            for k in range(8):
                kx, ky, kz = k & 1, (k >> 1) & 1, k >> 2
                if vz[kz] and vy[ky] and vx[kx]:
                    wt = wx[kx] * wy[ky] * wz[kz]
                    for c in range(c_n):
                        out[c, p] += inp[c, jz[kz], jy[ky], jx[kx]] * wt


def sample_trilinear(inp: np.ndarray, grid: np.ndarray, *, border: bool) -> np.ndarray:
    """(C, D, H, W) float32 volume, (P, 3) float32 grid_sample coordinates (x, y, z in [-1, 1])
    -> (C, P) float32 trilinear samples; outside: zeros, or the border value with ``border``."""
    inp = np.ascontiguousarray(inp, dtype=np.float32)
    grid = np.ascontiguousarray(grid, dtype=np.float32)
    out = np.empty((inp.shape[0], grid.shape[0]), np.float32)
    _sample(inp, grid, bool(border), out)
    return out
