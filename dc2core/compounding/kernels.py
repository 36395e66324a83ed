"""Compiled (numba) loops of the compounding engine: splat, finalize, hole filling.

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


# ----------------------------------------------------------------------------------------------
# hole filling: normalised box filter, evaluated only at holes, slab by slab
# ----------------------------------------------------------------------------------------------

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
