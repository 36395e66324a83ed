"""The splatting engine: paste frame pixels into voxel accumulators (torch CPU scatter).

Each frame's pixel (row r, col c) maps affinely to a continuous voxel index
``v = A_f @ (c, r, 1)`` with ``A_f = inv(D S) [R_f[:, 0] sx, R_f[:, 1] sy, t_f - origin]``
(``D S`` the grid's direction times spacing, ``R_f, t_f`` frame f's pose). For a chunk of frames
``v`` is one batched matrix product over the precomputed field-pixel coordinates; the flat voxel
index is then integer arithmetic, and the accumulation is ``scatter_add_`` (about twice as fast
as ``np.bincount`` here, and with no grid-sized temporary per chunk).

Accumulators are float64 (a complex128 pair (sum w x, sum w) where a weight is needed) on a grid padded by one voxel before and two after each axis: pixels
that fall outside the grid are clamped onto the padding and cropped away, so no per-pixel mask is
needed. In nearest/mean mode with uint8 frames the hit count rides in the same float64 sum as
``value + 2**32`` (exact integers, decoded at the end), which halves the scatter work.
"""
from __future__ import annotations

import warnings

import numpy as np

from ..runtime import setup_torch

PAD_LO = 1
PAD_HI = 2
_PACK = float(2 ** 32)
#: pixels per chunk (bounded working memory: about 60 bytes per pixel)
CHUNK_PIXELS = 1 << 18
WORK_BYTES_PER_PIXEL = 64


def frame_to_index_affines(poses: np.ndarray, pixel_spacing, grid) -> np.ndarray:
    """(T, 4, 4) frame_to_world -> (T, 3, 3) float64 maps (col, row, 1) -> continuous (i, j, k)."""
    sx, sy = pixel_spacing
    ds_inv = np.linalg.inv(grid.direction * grid.spacing[None, :])
    cols = np.stack([poses[:, :3, 0] * sx, poses[:, :3, 1] * sy, poses[:, :3, 3] - grid.origin], axis=2)
    return np.einsum("ij,tjk->tik", ds_inv, cols)


def padded_shape(grid) -> tuple[int, int, int]:
    """(Pz, Py, Px) of the accumulators."""
    nx, ny, nz = grid.size
    return nz + PAD_LO + PAD_HI, ny + PAD_LO + PAD_HI, nx + PAD_LO + PAD_HI


def packable(frames: np.ndarray, pixel_spacing, grid) -> bool:
    """True when nearest/mean may carry the hit count inside the value sum, exactly.

    Needs integer values in [0, 255] and a bound on hits per voxel (frames x pixels that fit in a
    voxel's diagonal) below 2**21, so ``hits * 2**32 + sum`` stays an exact float64 integer.
    """
    if frames.dtype != np.uint8:
        return False
    diag = float(np.linalg.norm(grid.spacing))
    per_frame = (np.ceil(diag / pixel_spacing[0]) + 1) * (np.ceil(diag / pixel_spacing[1]) + 1)
    return frames.shape[0] * per_frame < 2 ** 21


def accumulator_bytes(grid, *, interpolation: str, compounding: str, packed: bool) -> int:
    """Bytes of the padded float64 accumulators the engine allocates for ``grid``."""
    n = int(np.prod(padded_shape(grid), dtype=np.int64))
    if compounding == "max":
        return n * (4 + 8)
    return n * (8 if (packed and interpolation == "nearest") else 16)  # float64, or complex128


def splat(frames: np.ndarray, pixel_spacing, poses: np.ndarray, grid, field: np.ndarray, *,
          interpolation: str = "nearest", compounding: str = "mean", progress=None,
          chunk_pixels: int = CHUNK_PIXELS, threads: int = 1):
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
        chunk_pixels: pixels per chunk (about one 480x640 frame by default: cache-sized temporaries).
        threads: torch threads for the splat (restored afterwards). One by default: the work is
            memory-bound and on a small shared VM two threads measured 2x slower than one.

    Returns:
        (value, weight): (nz, ny, nx) float32 arrays; value is the compounded intensity (0 where
        weight is 0), weight the hit count (nearest) or the sum of splat weights (linear).
    """
    torch = setup_torch()
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _splat(torch, frames, pixel_spacing, poses, grid, field, interpolation=interpolation,
                      compounding=compounding, progress=progress, chunk_pixels=chunk_pixels)
    finally:
        torch.set_num_threads(prev)


def _splat(torch, frames, pixel_spacing, poses, grid, field, *, interpolation, compounding, progress, chunk_pixels):
    t, h, w = frames.shape
    rows, cols = np.nonzero(field)
    npix = rows.size
    full = npix == h * w
    pix = torch.from_numpy(np.flatnonzero(field.ravel()))
    coords = torch.from_numpy(np.stack([cols, rows]).astype(np.float32))  # (2, Npix): col, row
    affines = frame_to_index_affines(poses, pixel_spacing, grid)
    shift = PAD_LO + (0.5 if interpolation == "nearest" else 0.0)
    affines[:, :, 2] += shift  # padded index; nearest: trunc(v + 0.5) = round
    n = np.array(grid.size, dtype=np.float64)
    # affine map: extremes over the field are at its bounding-box corners
    corners = np.array([[cols.min(), rows.min(), 1], [cols.max(), rows.min(), 1],
                        [cols.min(), rows.max(), 1], [cols.max(), rows.max(), 1]], dtype=np.float64)
    cv = np.einsum("tij,cj->tci", affines, corners)
    limit = n + PAD_LO  # keep floor(v) in [0, n + PAD_LO] and floor(v) + 1 inside the padding
    inside = ((cv >= 1e-3) & (cv <= limit - 1e-3)).all(axis=(1, 2))  # margin for float32 rounding
    pz, py, px = padded_shape(grid)
    nvox = pz * py * px
    idx_dtype = torch.int32 if nvox < 2 ** 31 else torch.int64
    coef = torch.tensor([1, px, px * py], dtype=idx_dtype).view(1, 3, 1)
    packed = interpolation == "nearest" and compounding == "mean" and packable(frames, pixel_spacing, grid)
    # numpy zeros are calloc'ed: pages are zeroed lazily, only where pixels land.
    # mean, not packed: one complex128 accumulator, real = sum(w x), imag = sum(w): one scatter
    # (one cache miss) per pixel and corner instead of two.
    wacc = None
    if compounding == "max":
        acc = torch.full((nvox,), -np.inf, dtype=torch.float32)
        wacc = torch.from_numpy(np.zeros(nvox, dtype=np.float64))
    elif packed:
        acc = torch.from_numpy(np.zeros(nvox, dtype=np.float64))
    else:
        acc = torch.from_numpy(np.zeros(nvox, dtype=np.complex128))
    a32 = torch.from_numpy(affines.astype(np.float32))
    lim = torch.from_numpy(limit.astype(np.float32)).view(1, 3, 1)
    per = max(1, chunk_pixels // max(npix, 1))
    with warnings.catch_warnings():  # read-only frames (memory-mapped files) are only read here
        warnings.simplefilter("ignore", UserWarning)
        frames_t = torch.from_numpy(np.ascontiguousarray(frames))
    if progress is not None:
        progress.stage("compound", total=t)
    for s in range(0, t, per):
        e = min(t, s + per)
        m = a32[s:e]
        v = torch.baddbmm(m[:, :, 2:3].expand(-1, -1, npix), m[:, :, :2], coords.expand(e - s, -1, -1))
        if not inside[s:e].all():
            v.clamp_(min=0.0)
            torch.minimum(v, lim, out=v)
        vals = frames_t[s:e].reshape(e - s, -1)
        if not full:
            vals = vals.index_select(1, pix)
        if interpolation == "nearest":
            flat = (v.to(idx_dtype).mul_(coef)).sum(1, dtype=idx_dtype).ravel()
            if idx_dtype == torch.int32:
                flat = flat.long()
            if compounding == "max":
                acc.scatter_reduce_(0, flat, vals.float().ravel(), reduce="amax", include_self=True)
                wacc.scatter_add_(0, flat, torch.ones(flat.numel(), dtype=torch.float64))
            elif packed:
                acc.scatter_add_(0, flat, vals.ravel().to(torch.float64).add_(_PACK))
            else:
                src = torch.complex(vals.ravel().to(torch.float64), torch.ones(flat.numel(), dtype=torch.float64))
                acc.scatter_add_(0, flat, src)
        else:
            base = v.floor()
            frac = (v - base).double()
            bi = base.to(idx_dtype).mul_(coef).sum(1, dtype=idx_dtype).long()  # (F, Npix)
            val = vals.to(torch.float64).ravel()
            idx = bi.ravel()
            wgt = [(1.0 - frac[:, a], frac[:, a]) for a in range(3)]  # per axis: (1 - f, f)
            if compounding != "max":
                pair = torch.empty(idx.numel(), dtype=torch.complex128)
                parts = torch.view_as_real(pair)  # (N, 2) view: real = w x, imag = w
            for dz in (0, 1):
                for dy in (0, 1):
                    wzy = wgt[2][dz] * wgt[1][dy]
                    for dx in (0, 1):
                        off = dx + dy * px + dz * px * py  # a shifted view instead of idx + off
                        if compounding == "max":
                            wt = (wzy * wgt[0][dx]).ravel()
                            wacc[off:].scatter_add_(0, idx, wt)
                            src = torch.where(wt > 0, val, -np.inf).float()
                            acc[off:].scatter_reduce_(0, idx, src, reduce="amax", include_self=True)
                        else:
                            torch.mul(wzy.ravel(), wgt[0][dx].ravel(), out=parts[:, 1])
                            torch.mul(parts[:, 1], val, out=parts[:, 0])
                            acc[off:].scatter_add_(0, idx, pair)
        if progress is not None:
            progress.update(e, t)
    if progress is not None:
        progress.close()
    if acc.is_complex():
        pair = torch.view_as_real(acc).view(pz, py, px, 2).numpy()
        return _finalize(pair[..., 0], pair[..., 1], packed=False, compounding=compounding)
    return _finalize(acc.view(pz, py, px).numpy(), None if wacc is None else wacc.view(pz, py, px).numpy(),
                     packed=packed, compounding=compounding)


def _finalize(acc: np.ndarray, wacc, *, packed: bool, compounding: str, slab: int = 1):
    """Crop the padding and turn sums into (value, weight) float32, a few z-slices at a time
    (cache-sized temporaries instead of several grid-sized float64 ones)."""
    pz, py, px = acc.shape
    nz, ny, nx = pz - PAD_LO - PAD_HI, py - PAD_LO - PAD_HI, px - PAD_LO - PAD_HI
    value = np.empty((nz, ny, nx), np.float32)
    weight = np.empty((nz, ny, nx), np.float32)
    inv = 1.0 / _PACK  # a power of two: exact
    for z0 in range(0, nz, slab):
        z1 = min(nz, z0 + slab)
        a = acc[PAD_LO + z0:PAD_LO + z1, PAD_LO:PAD_LO + ny, PAD_LO:PAD_LO + nx]
        if packed:
            hits = np.floor(a * inv)
            total = a - hits * _PACK
        else:
            hits = wacc[PAD_LO + z0:PAD_LO + z1, PAD_LO:PAD_LO + ny, PAD_LO:PAD_LO + nx]
            total = a
        w32 = weight[z0:z1]
        w32[...] = hits
        if compounding == "max":
            value[z0:z1] = np.where(w32 > 0, total, 0.0)
        else:  # the sum is 0 where nothing hit; the quotient needs float32 precision only
            v32 = value[z0:z1]
            v32[...] = total
            np.divide(v32, np.maximum(w32, np.float32(1e-30)), out=v32)
    return value, weight
