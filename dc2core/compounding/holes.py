"""Hole filling of a compounded volume: a normalised box filter evaluated at the holes only.

Compiled (numba) loops, in exact fixed-point integer sums (so the result does not depend on the
order of the sums, the slab size or the threads), slab by slab with the xy sums of each slice
kept in a ring of slices: working memory of about 128 MiB whatever the grid
(:func:`fill_work_bytes`, which :func:`dc2core.compounding.estimate_memory` counts).
"""
from __future__ import annotations

import numpy as np
from numba import prange

from .kernels import _jit

__all__ = ["fill_holes", "fill_work_bytes", "fill_ring_slices"]


@_jit(parallel=True)
def _row_flags(image, coverage, row_hit, row_hole, row_max):
    """row_hit[z, y] / row_hole[z, y]: row (z, y) has a hit voxel (coverage > 0) / a hole;
    row_max[z, y]: the largest |image| of its hit voxels."""
    nz, ny, nx = coverage.shape
    for z in prange(nz):
        for y in range(ny):
            hit = False
            hole = False
            big = 0.0
            for x in range(nx):
                if coverage[z, y, x] > 0.0:
                    hit = True
                    big = max(big, abs(image[z, y, x]))
                else:
                    hole = True
            row_hit[z, y] = hit
            row_hole[z, y] = hole
            row_max[z, y] = big


@_jit()
def _row_sums(image, coverage, z, y, hx, scale, out_n, out_d):
    """Running sums along x (half-width hx, clipped) of round(image * scale) and of the hit
    indicator, over hit voxels of row (z, y)."""
    nx = image.shape[2]
    sn = 0
    sd = 0
    for x in range(min(hx, nx)):
        if coverage[z, y, x] > 0.0:
            sn += np.int64(np.rint(image[z, y, x] * scale))
            sd += 1
    for x in range(nx):
        xa = x + hx
        if xa < nx and coverage[z, y, xa] > 0.0:
            sn += np.int64(np.rint(image[z, y, xa] * scale))
            sd += 1
        xr = x - hx - 1
        if xr >= 0 and coverage[z, y, xr] > 0.0:
            sn -= np.int64(np.rint(image[z, y, xr] * scale))
            sd -= 1
        out_n[x] = sn
        out_d[x] = sd


@_jit(parallel=True)
def _box_xy(image, coverage, z0, z1, hy, hx, scale, num, den, row_hit):
    """num/den[z % R] (R = len(num), a ring of slices) = 2D box sums (half-widths hy, hx, clipped
    to the grid) of round(image * scale) * hit (int64) and of hit (int32), for slices z0 .. z1 - 1.
    Integer sums: exact, so the running windows along x and y give the box sums whatever the
    order. Rows without a hit contribute zeros without being scanned."""
    ny, nx = image.shape[1], image.shape[2]
    ring = num.shape[0]
    k = 2 * hy + 2  # x-sums of the rows in the y window, and the one leaving it
    for zj in prange(z1 - z0):
        z = z0 + zj
        zi = z % ring
        rows_n = np.zeros((k, nx), np.int64)
        rows_d = np.zeros((k, nx), np.int32)
        acc_n = np.zeros(nx, np.int64)
        acc_d = np.zeros(nx, np.int32)
        for y in range(-hy, ny):
            ya = y + hy  # entering the window
            if ya < ny:
                s = ya % k
                if row_hit[z, ya]:
                    _row_sums(image, coverage, z, ya, hx, scale, rows_n[s], rows_d[s])
                    for x in range(nx):
                        acc_n[x] += rows_n[s, x]
                        acc_d[x] += rows_d[s, x]
                else:
                    rows_n[s, :] = 0
                    rows_d[s, :] = 0
            if y < 0:
                continue
            yr = y - hy - 1  # leaving it
            if yr >= 0 and row_hit[z, yr]:
                s = yr % k
                for x in range(nx):
                    acc_n[x] -= rows_n[s, x]
                    acc_d[x] -= rows_d[s, x]
            for x in range(nx):
                num[zi, y, x] = acc_n[x]
                den[zi, y, x] = acc_d[x]


@_jit(parallel=True)
def _box_z_fill(image, coverage, z0, z1, hz, scale, num, den, near, row_hole):
    """For holes in slices z0 .. z1 - 1: the box sum is the xy sums (the ring ``num``/``den``,
    slice z at z % R) summed over the z window, kept as a running (exact, integer) window per
    row; where some hit voxel is in the box, image = num / (den scale). Rows with no hole or no
    hit in reach (``near``) are not written."""
    nz, ny, nx = image.shape
    ring = num.shape[0]
    for y in prange(ny):
        wn = np.zeros(nx, np.int64)
        wd = np.zeros(nx, np.int32)
        for zz in range(max(0, z0 - hz), min(nz, z0 + hz + 1)):
            for x in range(nx):
                wn[x] += num[zz % ring, y, x]
                wd[x] += den[zz % ring, y, x]
        for z in range(z0, z1):
            if z > z0:
                za = z + hz
                if za < nz:
                    for x in range(nx):
                        wn[x] += num[za % ring, y, x]
                        wd[x] += den[za % ring, y, x]
                zr = z - hz - 1
                if zr >= 0:
                    for x in range(nx):
                        wn[x] -= num[zr % ring, y, x]
                        wd[x] -= den[zr % ring, y, x]
            if not (near[z, y] and row_hole[z, y]):
                continue
            for x in range(nx):
                if coverage[z, y, x] <= 0.0 and wd[x] > 0:
                    image[z, y, x] = np.float32(wn[x] / (wd[x] * scale))


def _reach(row_hit: np.ndarray, hz: int, hy: int) -> np.ndarray:
    """(nz, ny) bool: some row within hz slices and hy rows has a hit (a box dilation, by
    cumulative sums)."""
    c = np.pad(np.cumsum(np.cumsum(row_hit.astype(np.int32), axis=0), axis=1), ((1, 0), (1, 0)))
    nz, ny = row_hit.shape
    z = np.arange(nz)
    y = np.arange(ny)
    z0, z1 = np.clip(z - hz, 0, nz), np.clip(z + hz + 1, 0, nz)
    y0, y1 = np.clip(y - hy, 0, ny), np.clip(y + hy + 1, 0, ny)
    total = c[z1][:, y1] - c[z0][:, y1] - c[z1][:, y0] + c[z0][:, y0]
    return total > 0


def fill_ring_slices(shape, half, slab_bytes: int = 128 << 20) -> tuple[int, int]:
    """(slab, ring): slices filled per pass and slices of xy box sums kept (slab + 2 hz), for
    about ``slab_bytes`` of sums (12 bytes a voxel; at least one slice and its halo)."""
    nz, ny, nx = shape
    hz = int(half[0])
    per_slice = ny * nx * 12
    slab = min(nz, max(1, slab_bytes // per_slice - 2 * hz))
    return slab, min(nz, slab + 2 * hz)


def fill_work_bytes(shape, half, slab_bytes: int = 128 << 20) -> int:
    """Bytes :func:`fill_holes` allocates for a grid of ``shape`` (the ring of sums, row flags)."""
    nz, ny, nx = shape
    return fill_ring_slices(shape, half, slab_bytes)[1] * ny * nx * 12 + nz * ny * 11


def _scale(big: float, half) -> float:
    """A power of two s with round(|v| s) * (box voxels) < 2**62 for |v| <= big: the fixed-point
    scale of the integer box sums (about 2**43 for 0..255 intensities and a 11^3 box)."""
    box = float(np.prod([2 * int(h) + 1 for h in half]))
    if not big > 0:
        return 1.0
    return float(2.0 ** min(60, np.floor(np.log2(2.0 ** 61 / (big * box)))))


def fill_holes(image: np.ndarray, coverage: np.ndarray, half, slab_bytes: int = 128 << 20) -> np.ndarray:
    """Give each voxel with coverage 0 the mean of the hit voxels (coverage > 0) in the box of
    half-widths ``half`` = (hz, hy, hx) voxels around it (clipped to the grid), when there are
    any; other voxels keep their value. In place on ``image`` (float32 (nz, ny, nx)); returns it.

    The normalised box filter ``uniform_filter(image * hit) / uniform_filter(hit)`` at the holes,
    computed with running sums along x, y and z in fixed point (the values times a power of two,
    rounded: :func:`_scale`, exact integer sums, ~1e-13 of the largest value), so the order of
    the sums cannot matter, slab by slab (skipping slabs and rows without holes or without hits
    near them). The xy sums of each slice are computed once, into a ring of slices of about
    ``slab_bytes`` (:func:`fill_work_bytes`); the result does not depend on the slab size.
    """
    hz, hy, hx = (int(h) for h in half)
    nz, ny, nx = image.shape
    row_hit = np.zeros((nz, ny), np.bool_)
    row_hole = np.zeros((nz, ny), np.bool_)
    row_max = np.zeros((nz, ny), np.float64)
    _row_flags(image, coverage, row_hit, row_hole, row_max)
    scale = _scale(float(row_max.max(initial=0.0)), half)
    near = _reach(row_hit, hz, hy)
    has_hit = row_hit.any(axis=1)
    has_hole = (row_hole & near).any(axis=1)
    slab, ring = fill_ring_slices(image.shape, half, slab_bytes)
    num = den = None  # allocated once, reused by every slab (fresh pages cost page faults)
    done = (0, 0)  # slices whose sums are in the ring
    for z0 in range(0, nz, slab):
        z1 = min(nz, z0 + slab)
        s0, s1 = max(0, z0 - hz), min(nz, z1 + hz)
        if not has_hole[z0:z1].any() or not has_hit[s0:s1].any():
            continue
        if num is None:
            num = np.empty((ring, ny, nx), np.int64)
            den = np.empty(num.shape, np.int32)
        first = max(s0, done[1]) if done[0] <= s0 <= done[1] else s0
        _box_xy(image, coverage, first, s1, hy, hx, scale, num, den, row_hit)
        done = (s0, s1)
        _box_z_fill(image, coverage, z0, z1, hz, scale, num, den, near, row_hole)
    return image
