"""The splatting engine: paste frame pixels into voxel accumulators (compiled numba loops).

Each frame's pixel (row r, col c) maps affinely to a continuous voxel index
``v = A_f @ (c, r, 1)`` with ``A_f = inv(D S) [R_f[:, 0] sx, R_f[:, 1] sy, t_f - origin]``
(``D S`` the grid's direction times spacing, ``R_f, t_f`` frame f's pose). The kernels in
:mod:`.kernels` walk the field as row runs ``(row, c0, c1)``, compute ``v`` per pixel in float64,
test it against the grid and accumulate, all in one fused loop (no per-chunk temporaries).

Accumulators:

- nearest, mean, uint8 frames whose hit count per voxel is provably below 2**24 / 255
  (:func:`packable`): the value sum and the hit count go straight into the float32 outputs
  (exact integers), and the division is in place: no extra grid-sized memory;
- nearest, mean, other frames: float64 sum and count, divided into float32 at the end;
- nearest, max: the float32 outputs directly (maximum, hit count);
- linear, mean: (sum w x, sum w) float64 pairs on a grid padded by one voxel each side, so a
  pixel whose 8 corners straddle the border needs one test, not eight;
- linear, max: padded float32 maximum and float64 weight sum.

The splat runs on one thread in a fixed (frame, row, column) order: bit-for-bit reproducible.
"""
from __future__ import annotations

import numpy as np

from . import kernels

PAD_LO = 1  # linear accumulators only
PAD_HI = 1
#: pixels per kernel call (progress is reported between calls; about ten 480x640 fans: few
#: calls, each of which must take the GIL back, as another thread may hold it meanwhile)
CHUNK_PIXELS = 1 << 21
#: working memory per field pixel of a chunk (the run table and the frame maps are tiny)
WORK_BYTES_PER_PIXEL = 8
_EXACT32 = 2 ** 24


def frame_to_index_affines(poses: np.ndarray, pixel_spacing, grid) -> np.ndarray:
    """(T, 4, 4) frame_to_world -> (T, 3, 3) float64 maps (col, row, 1) -> continuous (i, j, k)."""
    sx, sy = pixel_spacing
    ds_inv = np.linalg.inv(grid.direction * grid.spacing[None, :])
    cols = np.stack([poses[:, :3, 0] * sx, poses[:, :3, 1] * sy, poses[:, :3, 3] - grid.origin], axis=2)
    return np.einsum("ij,tjk->tik", ds_inv, cols)


def padded_shape(grid) -> tuple[int, int, int]:
    """(Pz, Py, Px) of the padded (linear) accumulators."""
    nx, ny, nz = grid.size
    return nz + PAD_LO + PAD_HI, ny + PAD_LO + PAD_HI, nx + PAD_LO + PAD_HI


def _hit_bound(n_frames: int, pixel_spacing, grid) -> float:
    """Upper bound on the pixels one voxel can receive: frames x pixels within a voxel diagonal."""
    diag = float(np.linalg.norm(grid.spacing))
    per_frame = (np.ceil(diag / pixel_spacing[0]) + 1) * (np.ceil(diag / pixel_spacing[1]) + 1)
    return float(n_frames) * float(per_frame)


def packable(frames: np.ndarray, pixel_spacing, grid) -> bool:
    """True when nearest/mean may sum values and count hits in the float32 outputs themselves.

    Needs integer values in [0, 255] and a bound on hits per voxel (frames x pixels that fit in a
    voxel's diagonal) with ``hits * 255 < 2**24``, so every partial sum is an exact float32 integer.
    """
    if frames.dtype != np.uint8:
        return False
    return _hit_bound(frames.shape[0], pixel_spacing, grid) * 255 < _EXACT32


def accumulator_bytes(grid, *, interpolation: str, compounding: str, packed: bool) -> int:
    """Bytes the engine allocates for ``grid`` beyond the two float32 outputs."""
    if interpolation == "nearest":
        if compounding == "max":
            return 0  # maximum and count live in the outputs (a float64 count only past 2**24 hits)
        return 0 if packed else grid.n_voxels * 16
    n = int(np.prod(padded_shape(grid), dtype=np.int64))
    return n * (4 + 8) if compounding == "max" else n * 16


def field_runs(field: np.ndarray) -> np.ndarray:
    """(R, 3) int64 runs (row, first col, end col) of True pixels, in raster order."""
    f = np.asarray(field, dtype=bool)
    edges = np.diff(np.pad(f, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    r0, c0 = np.nonzero(edges == 1)
    r1, c1 = np.nonzero(edges == -1)  # the same rows, in the same order
    return np.ascontiguousarray(np.stack([r0, c0, c1], axis=1).astype(np.int64))


def _slab_plan(affines: np.ndarray, runs: np.ndarray, grid):
    """For the parallel nearest kernel: the grid axis to cut along (the one the frames extend
    least along, relative to the grid) and each frame's (first, last) voxel index along it
    (from the field's bounding-box corners, with a margin for rounding)."""
    r0, r1 = float(runs[:, 0].min()), float(runs[:, 0].max())
    c0, c1 = float(runs[:, 1].min()), float(runs[:, 2].max() - 1)
    corners = np.array([[c0, r0, 1.0], [c1, r0, 1.0], [c0, r1, 1.0], [c1, r1, 1.0]])
    idx = np.einsum("tij,cj->tci", affines, corners)  # (T, 4, 3)
    lo, hi = idx.min(axis=1), idx.max(axis=1)
    n = np.array(grid.size, dtype=np.float64)
    axis = int(np.argmin(((hi - lo) / n).mean(axis=0)))
    frange = np.stack([np.floor(lo[:, axis] - 1e-6), np.floor(hi[:, axis] + 1e-6)], axis=1)
    frange = np.clip(frange, -1, n[axis]).astype(np.int64)
    return axis, np.ascontiguousarray(frange)


def _cuts(frange: np.ndarray, s: int, e: int, n: int, parts: int) -> np.ndarray:
    """P + 1 slab boundaries along the cut axis that give each slab about as many of the frames
    s .. e - 1 (by the centre of their index range)."""
    if parts <= 1:
        return np.array([0, n], np.int64)
    centre = np.clip(frange[s:e].mean(axis=1), 0, n)
    inner = np.quantile(centre, np.arange(1, parts) / parts)
    return np.concatenate([[0], np.clip(np.rint(inner), 0, n), [n]]).astype(np.int64)


def _nearest(frames, runs, affines, grid, total, count, s, e, frange, axis, parts):
    nx, ny, nz = grid.size
    if parts <= 1:  # the serial kernel: no parallel-region start per call
        kernels.nearest_mean_part(frames, runs, affines, nx, ny, nz, total, count, s, e, 0, grid.size[axis],
                                  frange, axis)
    else:
        kernels.nearest_mean(frames, runs, affines, nx, ny, nz, total, count, s, e,
                             _cuts(frange, s, e, grid.size[axis], parts), frange, axis)


def splat(frames: np.ndarray, pixel_spacing, poses: np.ndarray, grid, field: np.ndarray, *,
          interpolation: str = "nearest", compounding: str = "mean", progress=None,
          chunk_pixels: int = CHUNK_PIXELS, threads: int | None = None):
    """Paste field pixels of every frame into ``grid``.

    Args:
        frames: (T, H, W) uint8 or float32 intensities.
        pixel_spacing: (sx, sy) mm.
        poses: (T, 4, 4) float64 ``frame_to_world`` mm.
        grid: the target :class:`~dc2core.compounding.grid.Grid`.
        field: (H, W) bool, pixels to paste.
        interpolation: "nearest" (each pixel adds to the voxel that contains it) or "linear"
            (trilinear splat: weights (1-f)/f per axis to the 8 neighbouring voxel centres).
        compounding: "mean" (weighted mean) or "max" (largest value with a nonzero weight).
        progress: optional :class:`dc2core.progress.Progress`.
        chunk_pixels: pixels per kernel call (progress is reported between calls).
        threads: None (default): the splat runs on one thread, the final division on numba's
            threads. A number N > 1: the nearest/mean splat cuts the grid into N slabs, one
            thread each, every slab written in the fixed (frame, row, column) order, so the
            result is bit-for-bit the same as with one thread (the other splats stay on one
            thread). On the project's loaded 2-vCPU VM two threads measured no faster (the
            second core was busy), so one is the default.

    Returns:
        (value, weight): (nz, ny, nx) float32 arrays; value is the compounded intensity (0 where
        weight is 0), weight the hit count (nearest) or the sum of splat weights (linear).
    """
    import numba

    from ..runtime import caller_torch_threads

    prev = numba.get_num_threads()
    slabs = 1
    if threads is not None:
        slabs = max(1, int(threads))
    with caller_torch_threads():  # numba's OpenMP layer moves torch's thread count too
        if threads is not None:
            numba.set_num_threads(min(slabs, numba.config.NUMBA_NUM_THREADS))
        try:
            return _splat(frames, pixel_spacing, poses, grid, field, interpolation=interpolation,
                          compounding=compounding, progress=progress, chunk_pixels=chunk_pixels, slabs=slabs)
        finally:
            numba.set_num_threads(prev)


def _splat(frames, pixel_spacing, poses, grid, field, *, interpolation, compounding, progress, chunk_pixels,
           slabs=1):
    t = frames.shape[0]
    frames = np.ascontiguousarray(frames)
    if frames.dtype != np.uint8:
        frames = frames.astype(np.float32, copy=False)
    runs = field_runs(field)
    npix = int(np.asarray(field, dtype=bool).sum())
    affines = np.ascontiguousarray(frame_to_index_affines(np.asarray(poses, np.float64), pixel_spacing, grid))
    nx, ny, nz = grid.size
    shape = (nz, ny, nx)
    per = max(1, chunk_pixels // max(npix, 1))
    parts = slabs if interpolation == "nearest" and compounding == "mean" else 1
    if parts > 1:  # a chunk's frames are spread over the slabs: make chunks long enough to split
        per = max(per, 64)
    if progress is not None:
        progress.stage("compound", total=t)

    def chunks():
        for s in range(0, t, per):
            e = min(t, s + per)
            yield s, e
            if progress is not None:
                progress.update(e, t)

    # numpy zeros are calloc'ed: pages are zeroed lazily, only where pixels land
    if runs.shape[0] == 0:  # nothing to paste
        if progress is not None:
            progress.close()
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    if interpolation == "nearest":
        affines[:, :, 2] += 0.5  # floor(v + 0.5) = round
        value = np.zeros(shape, np.float32)
        exact32 = _hit_bound(t, pixel_spacing, grid) < _EXACT32
        axis, frange = _slab_plan(affines, runs, grid)
        if compounding == "max":
            count = np.zeros(shape, np.float32 if exact32 else np.float64)
            for s, e in chunks():
                kernels.nearest_max(frames, runs, affines, nx, ny, nz, value.reshape(-1), count.reshape(-1), s, e)
            weight = count if count.dtype == np.float32 else count.astype(np.float32)
        elif packable(frames, pixel_spacing, grid):
            weight = np.zeros(shape, np.float32)
            for s, e in chunks():
                _nearest(frames, runs, affines, grid, value.reshape(-1), weight.reshape(-1), s, e, frange, axis, parts)
            kernels.divide_inplace(value, weight)
        else:
            total = np.zeros(shape, np.float64)
            count = np.zeros(shape, np.float64)
            for s, e in chunks():
                _nearest(frames, runs, affines, grid, total.reshape(-1), count.reshape(-1), s, e, frange, axis, parts)
            kernels.divide_into(total, count, value)
            del total
            weight = count.astype(np.float32)
    else:
        affines[:, :, 2] += PAD_LO
        pz, py, px = padded_shape(grid)
        value = np.empty(shape, np.float32)
        weight = np.empty(shape, np.float32)
        if compounding == "max":
            best = np.full((pz, py, px), -np.inf, np.float32)
            wsum = np.zeros((pz, py, px), np.float64)
            for s, e in chunks():
                kernels.linear_max(frames, runs, affines, px, py, pz, best.reshape(-1), wsum.reshape(-1), s, e)
            kernels.finalize_linear_max(best, wsum, PAD_LO, value, weight)
        else:
            acc = np.zeros((pz, py, px, 2), np.float64)
            for s, e in chunks():
                kernels.linear_mean(frames, runs, affines, px, py, pz, acc.reshape(-1, 2), s, e)
            kernels.finalize_linear_mean(acc, PAD_LO, value, weight)
    if progress is not None:
        progress.close()
    return value, weight


def bilinear_tables(n_small: int, n_full: int):
    """Sampling tables of a length-``n_small`` axis standing for ``n_full`` pixels, as
    ``cv2.resize(..., INTER_LINEAR)`` samples it: full pixel p reads small pixels (i0[p], i1[p])
    with weight w[p] on i1, at the half-pixel-centred position (p + 0.5) n_small / n_full - 0.5,
    clamped at the ends. Returns (i0, i1) int64 and w float64, each (n_full,)."""
    pos = (np.arange(n_full, dtype=np.float64) + 0.5) * (n_small / n_full) - 0.5
    i0 = np.floor(pos).astype(np.int64)
    w = pos - i0
    low, high = i0 < 0, i0 >= n_small - 1
    i0[low], w[low] = 0, 0.0
    i0[high], w[high] = n_small - 1, 0.0
    return np.ascontiguousarray(i0), np.minimum(i0 + 1, n_small - 1), np.ascontiguousarray(w)


def index_boxes(affines: np.ndarray, rows, cols) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame bounding boxes (lo, hi), each (T, 3) continuous (i, j, k), of the pixel
    rectangles ``rows[f, 0] .. rows[f, 1]`` x ``cols[f, 0] .. cols[f, 1]`` (inclusive) under
    ``affines`` (T, 3, 3) (col, row, 1) -> index."""
    rows, cols = np.asarray(rows, np.float64), np.asarray(cols, np.float64)
    corners = np.stack([np.stack([cols[:, a], rows[:, b], np.ones(len(rows))], 1) for a in (0, 1) for b in (0, 1)], 1)
    idx = np.einsum("tij,tcj->tci", affines, corners)  # (T, 4, 3)
    return idx.min(axis=1), idx.max(axis=1)


def splat_linear_box(values: np.ndarray, pixel_spacing, poses: np.ndarray, grid, field: np.ndarray, lo, hi, *,
                     frame_shape=None):
    """The trilinear mean splat (:func:`splat` with ``interpolation="linear"``) on the voxels
    ``lo <= (i, j, k) < hi`` of ``grid`` only, with accumulators for that box alone.

    Args:
        values: (T, H, W) uint8 or float32 per-pixel values; or, with ``frame_shape=(H, W)``,
            (T, h, w) float32 values at a lower resolution that stand for the (H, W) frames,
            sampled bilinearly per pixel (:func:`bilinear_tables`, the ``cv2.resize`` convention)
            inside the kernel, so no full-resolution copy is made.
        pixel_spacing: (sx, sy) mm of the full frames.
        poses: (T, 4, 4) ``frame_to_world`` mm.
        grid, field: the target grid and the (H, W) bool field of the full frames.
        lo, hi: (3,) int voxel index bounds (i, j, k), 0 <= lo < hi <= grid.size.

    Returns:
        (value, weight): float32 arrays of shape (hi - lo)[::-1], equal to the box ``[lo, hi)``
        of ``splat(values, ..., interpolation="linear")`` (bit for bit for full-resolution values:
        the same pixels reach each voxel in the same order with the same weights).
    """
    lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
    values = np.ascontiguousarray(values)
    if values.dtype != np.uint8:
        values = values.astype(np.float32, copy=False)
    lowres = frame_shape is not None
    if lowres:
        (H, W), (h, w) = frame_shape, values.shape[1:]
        ry0, ry1, rwy = bilinear_tables(h, H)
        cx0, cx1, cwx = bilinear_tables(w, W)
    else:
        ry0 = ry1 = cx0 = cx1 = np.zeros(1, np.int64)
        rwy = cwx = np.zeros(1, np.float64)
    runs = field_runs(field)
    shape = tuple(int(n) for n in (hi - lo)[::-1])
    if runs.shape[0] == 0:
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    affines = np.ascontiguousarray(frame_to_index_affines(np.asarray(poses, np.float64), pixel_spacing, grid))
    affines[:, :, 2] += PAD_LO
    # padded coordinates: care voxel v sits at v + 1; the box adds one voxel each side so that every
    # pixel reaching a care voxel has its 8 corners in the box
    size = hi - lo + 2
    t = values.shape[0]
    rows = np.broadcast_to([runs[:, 0].min(), runs[:, 0].max()], (t, 2))
    cols = np.broadcast_to([runs[:, 1].min(), runs[:, 2].max() - 1], (t, 2))
    flo, fhi = index_boxes(affines, rows, cols)
    use = ((fhi + 1e-6 >= lo) & (flo - 1e-6 < lo + size - 1)).all(axis=1)  # margin: einsum vs kernel rounding
    acc = np.zeros((int(size[2]), int(size[1]), int(size[0]), 2), np.float64)
    kernels.linear_mean_box(values, lowres, ry0, ry1, rwy, cx0, cx1, cwx, runs, affines, int(lo[0]), int(lo[1]),
                            int(lo[2]), int(size[0]), int(size[1]), int(size[2]), acc.reshape(-1, 2),
                            np.ascontiguousarray(use), 0, t)
    value = np.empty(shape, np.float32)
    weight = np.empty(shape, np.float32)
    kernels.finalize_linear_mean(acc, PAD_LO, value, weight)
    return value, weight


def fill_holes(image: np.ndarray, coverage: np.ndarray, half) -> np.ndarray:
    """Normalised box filter of half-widths ``half`` (z, y, x) voxels, evaluated at the holes
    only (see :func:`.holes.fill_holes`). In place on ``image`` when it is a C-contiguous
    float32 array (as :func:`splat` returns it); returns the filled image."""
    image = np.require(image, np.float32, "C")
    from .holes import fill_holes as fill

    return fill(image, np.require(coverage, np.float32, "C"), half)


def warm_up() -> None:
    """Load the compiled kernels a reconstruction uses (the nearest mean splat of uint8 frames, the
    hole filling, the box-limited linear splat of network-resolution probabilities and the
    closing) by running them on a few voxels. Each kernel's first call in a process loads it
    from numba's cache (or compiles it, once per install): done here, up front, that Python-heavy
    work does not compete for the GIL with a thread started afterwards (the segmentation
    network), which then runs beside the kernels themselves (they release the GIL)."""
    from ..runtime import caller_torch_threads

    with caller_torch_threads():  # the first parallel kernel starts OpenMP's threads, torch's too
        _warm_up()


def _warm_up() -> None:
    from .grid import Grid
    from .holes import fill_holes as fill
    from .morphology import close6

    grid = Grid(np.zeros(3), np.ones(3), np.eye(3), (3, 3, 3))
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[1, 2, 3] = 1.0
    field = np.ones((3, 3), bool)
    value, weight = splat(np.full((2, 3, 3), 9, np.uint8), (1.0, 1.0), poses, grid, field)
    fill(value, weight, (1, 1, 1))
    splat_linear_box(np.full((2, 2, 2), 0.75, np.float32), (1.0, 1.0), poses, grid, field, np.zeros(3, np.int64),
                     np.array(grid.size), frame_shape=(3, 3))
    close6(weight > 0)
