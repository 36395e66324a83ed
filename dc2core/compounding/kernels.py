"""Compiled (numba) loops of the compounding engine: splat and finalize (hole filling: :mod:`.holes`;
the labelmap's closing: :mod:`.morphology`, both with this module's :func:`_jit`).

Every splat kernel walks frames ``f0 .. f1 - 1``, the field's row runs ``(row, c0, c1)`` and the
pixels of each run in that order, computes the pixel's continuous voxel index from the frame's
(3, 3) map ``(col, row, 1) -> index`` in float64, checks it against the grid and accumulates:
one fused pass, no per-pixel temporaries. The splat itself runs on one thread, so the order in
which a voxel receives its pixels is fixed (frame, row, column) and results are reproducible
bit for bit. Finalize is parallel over slices, every output voxel computed by one thread from a fixed
sequence of inputs; hole filling sums in exact fixed-point integers: both deterministic too.

Compiled code is cached (``cache=True``): in ``__pycache__`` beside this file, or, where that
is not writable (a read-only install), in numba's user-wide cache directory (``NUMBA_CACHE_DIR``
when set). Where no cache location is writable at all, the kernels are compiled in each process.
"""
from __future__ import annotations

import numba
import numpy as np
from numba import prange


def _jit(parallel: bool = False, **kw):
    def wrap(fn):
        try:
            return numba.njit(cache=True, nogil=True, parallel=parallel, **kw)(fn)
        except RuntimeError:  # no writable cache location: compile per process instead
            return numba.njit(cache=False, nogil=True, parallel=parallel, **kw)(fn)
    return wrap


# ----------------------------------------------------------------------------------------------
# splat kernels. ``aff`` (T, 3, 3) float64 maps (col, row, 1) to the index in the accumulator's
# coordinates (nearest: + 0.5, so floor = round; linear: + the padding).
# ----------------------------------------------------------------------------------------------

@_jit()
def _run_inside(bx, by, bz, a00, a10, a20, c0, c1, x0, x1, y0, y1, z0, z1):
    """True when every pixel c0 .. c1 - 1 of a run has its index in [x0, x1) x [y0, y1) x [z0, z1).
    Each coordinate b + a * c is monotone in c in floating point too, so the two ends decide."""
    if c1 <= c0:
        return False
    ce = c1 - 1
    xs, xe = bx + a00 * c0, bx + a00 * ce
    ys, ye = by + a10 * c0, by + a10 * ce
    zs, ze = bz + a20 * c0, bz + a20 * ce
    return (min(xs, xe) >= x0 and max(xs, xe) < x1 and min(ys, ye) >= y0 and max(ys, ye) < y1
            and min(zs, ze) >= z0 and max(zs, ze) < z1)


@_jit()
def nearest_mean_part(frames, runs, aff, nx, ny, nz, total, count, f0, f1, lo, hi, frange, axis):
    """nearest_mean for the voxels with lo <= index[axis] < hi only (frames whose index range
    ``frange`` misses that slab are skipped)."""
    bx0, by0, bz0 = 0.0, 0.0, 0.0
    bx1, by1, bz1 = float(nx), float(ny), float(nz)
    if axis == 0:
        bx0, bx1 = float(lo), float(hi)
    elif axis == 1:
        by0, by1 = float(lo), float(hi)
    else:
        bz0, bz1 = float(lo), float(hi)
    sxy = nx * ny
    for f in range(f0, f1):
        if frange[f, 1] < lo or frange[f, 0] >= hi:
            continue
        a00, a01, a02 = aff[f, 0, 0], aff[f, 0, 1], aff[f, 0, 2]
        a10, a11, a12 = aff[f, 1, 0], aff[f, 1, 1], aff[f, 1, 2]
        a20, a21, a22 = aff[f, 2, 0], aff[f, 2, 1], aff[f, 2, 2]
        for q in range(runs.shape[0]):
            r = runs[q, 0]
            bx = a01 * r + a02
            by = a11 * r + a12
            bz = a21 * r + a22
            c0, c1 = runs[q, 1], runs[q, 2]
            if _run_inside(bx, by, bz, a00, a10, a20, c0, c1, bx0, bx1, by0, by1, bz0, bz1):
                for c in range(c0, c1):  # the whole run is in the box: no per-pixel test
                    k = int(bz + a20 * c) * sxy + int(by + a10 * c) * nx + int(bx + a00 * c)
                    total[k] += frames[f, r, c]
                    count[k] += 1.0
                continue
            for c in range(c0, c1):
                x = bx + a00 * c
                y = by + a10 * c
                z = bz + a20 * c
                if x >= bx0 and x < bx1 and y >= by0 and y < by1 and z >= bz0 and z < bz1:
                    k = int(z) * sxy + int(y) * nx + int(x)
                    total[k] += frames[f, r, c]
                    count[k] += 1.0


@_jit(parallel=True)
def nearest_mean(frames, runs, aff, nx, ny, nz, total, count, f0, f1, cuts, frange, axis):
    """total[k] += value, count[k] += 1 for the voxel k nearest each pixel (flat (nz, ny, nx)).

    The grid is cut along ``axis`` at ``cuts`` (P + 1 ascending voxel indices) into P slabs, one
    task each: every voxel is written by one task only, in (frame, row, column) order, so the
    result is the same bit for bit for any P (P = 1: one thread)."""
    for p in prange(cuts.shape[0] - 1):
        nearest_mean_part(frames, runs, aff, nx, ny, nz, total, count, f0, f1, cuts[p], cuts[p + 1],
                           frange, axis)


@_jit()
def nearest_max(frames, runs, aff, nx, ny, nz, best, count, f0, f1):
    """best[k] = max of the values reaching voxel k (0 until the first), count[k] += 1."""
    fx, fy, fz = float(nx), float(ny), float(nz)
    sxy = nx * ny
    for f in range(f0, f1):
        a00, a01, a02 = aff[f, 0, 0], aff[f, 0, 1], aff[f, 0, 2]
        a10, a11, a12 = aff[f, 1, 0], aff[f, 1, 1], aff[f, 1, 2]
        a20, a21, a22 = aff[f, 2, 0], aff[f, 2, 1], aff[f, 2, 2]
        for q in range(runs.shape[0]):
            r = runs[q, 0]
            bx = a01 * r + a02
            by = a11 * r + a12
            bz = a21 * r + a22
            for c in range(runs[q, 1], runs[q, 2]):
                x = bx + a00 * c
                y = by + a10 * c
                z = bz + a20 * c
                if x >= 0.0 and x < fx and y >= 0.0 and y < fy and z >= 0.0 and z < fz:
                    k = int(z) * sxy + int(y) * nx + int(x)
                    v = frames[f, r, c]
                    if count[k] == 0.0 or v > best[k]:
                        best[k] = v
                    count[k] += 1.0


@_jit(inline="always")
def _linear_corners(acc, k, px, sxy, x, y, z, v):
    ix, iy, iz = int(x), int(y), int(z)
    gx, gy, gz = x - ix, y - iy, z - iz
    hx, hy, hz = 1.0 - gx, 1.0 - gy, 1.0 - gz
    k = iz * sxy + iy * px + ix
    w = hz * hy
    acc[k, 0] += w * hx * v
    acc[k, 1] += w * hx
    acc[k + 1, 0] += w * gx * v
    acc[k + 1, 1] += w * gx
    k2 = k + px
    w = hz * gy
    acc[k2, 0] += w * hx * v
    acc[k2, 1] += w * hx
    acc[k2 + 1, 0] += w * gx * v
    acc[k2 + 1, 1] += w * gx
    k2 = k + sxy
    w = gz * hy
    acc[k2, 0] += w * hx * v
    acc[k2, 1] += w * hx
    acc[k2 + 1, 0] += w * gx * v
    acc[k2 + 1, 1] += w * gx
    k2 = k + sxy + px
    w = gz * gy
    acc[k2, 0] += w * hx * v
    acc[k2, 1] += w * hx
    acc[k2 + 1, 0] += w * gx * v
    acc[k2 + 1, 1] += w * gx


@_jit()
def linear_mean(frames, runs, aff, px, py, pz, acc, f0, f1):
    """Trilinear splat into padded (pz, py, px) voxels: acc[k, 0] += w x, acc[k, 1] += w.

    A pixel is used when floor(index) is in [0, n - 2] per padded axis (its 8 corners are then
    inside the padded array; corners on the padding are cropped away later)."""
    lx, ly, lz = float(px - 1), float(py - 1), float(pz - 1)
    sxy = px * py
    for f in range(f0, f1):
        a00, a01, a02 = aff[f, 0, 0], aff[f, 0, 1], aff[f, 0, 2]
        a10, a11, a12 = aff[f, 1, 0], aff[f, 1, 1], aff[f, 1, 2]
        a20, a21, a22 = aff[f, 2, 0], aff[f, 2, 1], aff[f, 2, 2]
        for q in range(runs.shape[0]):
            r = runs[q, 0]
            bx = a01 * r + a02
            by = a11 * r + a12
            bz = a21 * r + a22
            c0, c1 = runs[q, 1], runs[q, 2]
            if _run_inside(bx, by, bz, a00, a10, a20, c0, c1, 0.0, lx, 0.0, ly, 0.0, lz):
                for c in range(c0, c1):
                    _linear_corners(acc, 0, px, sxy, bx + a00 * c, by + a10 * c, bz + a20 * c,
                                    float(frames[f, r, c]))
                continue
            for c in range(c0, c1):
                x = bx + a00 * c
                y = by + a10 * c
                z = bz + a20 * c
                if x >= 0.0 and x < lx and y >= 0.0 and y < ly and z >= 0.0 and z < lz:
                    _linear_corners(acc, 0, px, sxy, x, y, z, float(frames[f, r, c]))


@_jit()
def _axis_span(b, a, lo, hi, c0, c1):
    """Columns c0 <= c < c1 where lo <= b + a * c < hi may hold, widened by one column each side
    against rounding (the kernels still test each pixel): (first, end)."""
    if a == 0.0:
        if b >= lo and b < hi:
            return c0, c1
        return c0, c0
    t0 = (lo - b) / a
    t1 = (hi - b) / a
    if t0 > t1:
        t0, t1 = t1, t0
    t0 = min(max(t0, c0 - 2.0), c1 + 2.0)  # clipped before int(): no overflow for a tiny slope
    t1 = min(max(t1, c0 - 2.0), c1 + 2.0)
    s = max(c0, int(np.floor(t0)) - 1)
    e = min(c1, int(np.ceil(t1)) + 2)
    return s, max(s, e)


@_jit()
def linear_mean_box(values, lowres, ry0, ry1, rwy, cx0, cx1, cwx, runs, aff, ox, oy, oz, px, py, pz, acc,
                    use, f0, f1):
    """linear_mean into the box of padded voxels [ox, ox + px) x [oy, oy + py) x [oz, oz + pz) only.

    A pixel is used when floor(index) is in [o, o + n - 2] per axis (its 8 corners in the box);
    the corner arithmetic is the full grid's (``index - o`` is exact), so every voxel of the box
    whose 8-neighbourhood lies in the box gets exactly what :func:`linear_mean` gives it. Frames
    with ``use[f]`` False are skipped.

    Values: ``lowres`` False: ``values[f, r, c]``. ``lowres`` True: ``values`` (T, h, w) is sampled
    bilinearly at pixel (r, c): rows ``ry0[r], ry1[r]`` with weight ``rwy[r]`` on ``ry1``, columns
    ``cx0[c], cx1[c]`` with ``cwx[c]`` (a low-resolution map standing for the full frame).
    """
    xl, yl, zl = float(ox), float(oy), float(oz)
    xh, yh, zh = float(ox + px - 1), float(oy + py - 1), float(oz + pz - 1)
    sxy = px * py
    for f in range(f0, f1):
        if not use[f]:
            continue
        a00, a01, a02 = aff[f, 0, 0], aff[f, 0, 1], aff[f, 0, 2]
        a10, a11, a12 = aff[f, 1, 0], aff[f, 1, 1], aff[f, 1, 2]
        a20, a21, a22 = aff[f, 2, 0], aff[f, 2, 1], aff[f, 2, 2]
        for q in range(runs.shape[0]):
            r = runs[q, 0]
            bx = a01 * r + a02
            by = a11 * r + a12
            bz = a21 * r + a22
            s, e = _axis_span(bx, a00, xl, xh, runs[q, 1], runs[q, 2])
            s, e = _axis_span(by, a10, yl, yh, s, e)
            s, e = _axis_span(bz, a20, zl, zh, s, e)
            for c in range(s, e):
                x = bx + a00 * c
                y = by + a10 * c
                z = bz + a20 * c
                if x >= xl and x < xh and y >= yl and y < yh and z >= zl and z < zh:
                    if lowres:
                        wy, wx = rwy[r], cwx[c]
                        y0, y1, x0, x1 = ry0[r], ry1[r], cx0[c], cx1[c]
                        v = ((1.0 - wy) * ((1.0 - wx) * values[f, y0, x0] + wx * values[f, y0, x1])
                             + wy * ((1.0 - wx) * values[f, y1, x0] + wx * values[f, y1, x1]))
                    else:
                        v = float(values[f, r, c])
                    _linear_corners(acc, 0, px, sxy, x - xl, y - yl, z - zl, v)


@_jit()
def _max_corner(best, wsum, k, w, v):
    wsum[k] += w
    if w > 0.0 and v > best[k]:
        best[k] = v


@_jit()
def linear_max(frames, runs, aff, px, py, pz, best, wsum, f0, f1):
    """Trilinear splat, max compounding: wsum[k] += w; best[k] = max(best[k], x) where w > 0
    (``best`` starts at -inf)."""
    lx, ly, lz = float(px - 1), float(py - 1), float(pz - 1)
    sxy = px * py
    for f in range(f0, f1):
        a00, a01, a02 = aff[f, 0, 0], aff[f, 0, 1], aff[f, 0, 2]
        a10, a11, a12 = aff[f, 1, 0], aff[f, 1, 1], aff[f, 1, 2]
        a20, a21, a22 = aff[f, 2, 0], aff[f, 2, 1], aff[f, 2, 2]
        for q in range(runs.shape[0]):
            r = runs[q, 0]
            bx = a01 * r + a02
            by = a11 * r + a12
            bz = a21 * r + a22
            for c in range(runs[q, 1], runs[q, 2]):
                x = bx + a00 * c
                y = by + a10 * c
                z = bz + a20 * c
                if x >= 0.0 and x < lx and y >= 0.0 and y < ly and z >= 0.0 and z < lz:
                    ix, iy, iz = int(x), int(y), int(z)
                    gx, gy, gz = x - ix, y - iy, z - iz
                    hx, hy, hz = 1.0 - gx, 1.0 - gy, 1.0 - gz
                    v = np.float32(frames[f, r, c])
                    k = iz * sxy + iy * px + ix
                    _max_corner(best, wsum, k, hz * hy * hx, v)
                    _max_corner(best, wsum, k + 1, hz * hy * gx, v)
                    _max_corner(best, wsum, k + px, hz * gy * hx, v)
                    _max_corner(best, wsum, k + px + 1, hz * gy * gx, v)
                    _max_corner(best, wsum, k + sxy, gz * hy * hx, v)
                    _max_corner(best, wsum, k + sxy + 1, gz * hy * gx, v)
                    _max_corner(best, wsum, k + sxy + px, gz * gy * hx, v)
                    _max_corner(best, wsum, k + sxy + px + 1, gz * gy * gx, v)


# ----------------------------------------------------------------------------------------------
# finalize: sums -> float32 (value, weight), parallel over z slices (each voxel by one thread)
# ----------------------------------------------------------------------------------------------

@_jit(parallel=True)
def divide_inplace(value, count):
    """value = value / count where count > 0 (value, count (nz, ny, nx) float32)."""
    nz, ny, nx = value.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                c = count[z, y, x]
                if c > 0.0:
                    value[z, y, x] = value[z, y, x] / c


@_jit(parallel=True)
def divide_into(total, count, value):
    """value = float32(total / count) where count > 0, else 0."""
    nz, ny, nx = value.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                c = count[z, y, x]
                value[z, y, x] = np.float32(total[z, y, x] / c) if c > 0.0 else np.float32(0.0)


@_jit(parallel=True)
def finalize_linear_mean(acc, pad, value, weight):
    """Crop the padded (pz, py, px, 2) sums into value = sum(w x) / sum(w) and weight = sum(w)."""
    nz, ny, nx = value.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                s = acc[z + pad, y + pad, x + pad, 0]
                w = acc[z + pad, y + pad, x + pad, 1]
                w32 = np.float32(w)
                weight[z, y, x] = w32
                value[z, y, x] = np.float32(s / w) if w32 > 0.0 else np.float32(0.0)


@_jit(parallel=True)
def finalize_linear_max(best, wsum, pad, value, weight):
    nz, ny, nx = value.shape
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                w32 = np.float32(wsum[z + pad, y + pad, x + pad])
                weight[z, y, x] = w32
                value[z, y, x] = best[z + pad, y + pad, x + pad] if w32 > 0.0 else np.float32(0.0)
