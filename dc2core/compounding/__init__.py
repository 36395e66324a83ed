"""Tracked volume reconstruction: frames + poses -> volume; masks -> segmentation.

What PLUS's volume reconstructor and SlicerIGT do, in compiled (numba) loops:

- :func:`grid_for_sweep` fits an oriented :class:`Grid` around every imaging-field pixel;
- :func:`compound` pastes each field pixel into the grid (nearest voxel, or a trilinear splat to
  the 8 neighbours), compounds by weighted mean or maximum, optionally fills small gaps, and
  returns a :class:`Volume` (image + coverage on the grid);
- :func:`compound_masks` turns per-frame masks or probabilities into a uint8 labelmap on the
  same grid.

A sweep with an ``image_affine`` (a non-rigid PLUS calibration, see :mod:`dc2core.sweep`) is
pasted as PLUS pastes it: pixel (row i, col j) goes to ``poses[t] @ image_affine @ (j sx, i sy,
0, 1)``, i.e. through the calibration's full affine, and the fitted grid holds those positions.

One set of defaults, in :class:`CompoundConfig`. See docs/compounding.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError, ResourceError, SweepError
from ..field import detect_field
from ..geometry import average_rigid
from ..sweep import check_image_affine, check_rigid
from .grid import Grid, field_outline, grid_for_sweep, resolve_spacing
from ..compound_config import COMPOUNDINGS, INTERPOLATIONS, CompoundConfig
from .engine import WORK_BYTES_PER_PIXEL, CHUNK_PIXELS, accumulator_bytes, fill_holes, packable, splat

__all__ = ["Grid", "Volume", "CompoundConfig", "grid_for_sweep", "compound", "compound_masks",
           "estimate_memory"]

@dataclass(frozen=True)
class Volume:
    """A compounded volume.

    Attributes:
        image: (nz, ny, nx) float32 intensities (0 where nothing was pasted).
        coverage: (nz, ny, nx) float32 hit counts (nearest) or splat weight sums (linear).
        grid: the :class:`Grid` both live on.
        field: (H, W) bool imaging field whose pixels were pasted (the sweep's, or the one
            :func:`dc2core.field.detect_field` found), or None where not known.
    """

    image: np.ndarray
    coverage: np.ndarray
    grid: Grid
    field: np.ndarray | None = None

    @property
    def hit_fraction(self) -> float:
        """Fraction of voxels that received at least one pixel."""
        return float(np.count_nonzero(self.coverage)) / max(1, self.coverage.size)


def estimate_memory(grid: Grid, n_field_pixels: int, *, interpolation: str = "nearest",
                    compounding: str = "mean", packed: bool = True, fill_holes: bool | float = False) -> int:
    """Peak bytes :func:`compound` needs beyond its inputs: the engine's accumulators
    (:func:`.engine.accumulator_bytes`), the two float32 outputs, the per-chunk working set, and
    hole filling's ring of box sums (:func:`.holes.fill_work_bytes`; ``fill_holes``: the
    filling distance in mm, True = the largest allowed, 10 mm)."""
    from .holes import fill_work_bytes

    acc = accumulator_bytes(grid, interpolation=interpolation, compounding=compounding, packed=packed)
    out = grid.n_voxels * 4 * 2
    fill_mm = 10.0 if fill_holes is True else float(fill_holes or 0.0)
    if fill_mm > 0:
        out += fill_work_bytes(grid.shape, np.rint(fill_mm / grid.spacing).astype(int)[::-1])
    chunk = max(CHUNK_PIXELS, n_field_pixels) * WORK_BYTES_PER_PIXEL * (4 if interpolation == "linear" else 1)
    return int(acc + out + chunk)


def _check_memory(grid: Grid, npix: int, cfg: CompoundConfig, packed: bool, path) -> None:
    kw = dict(interpolation=cfg.interpolation, compounding=cfg.compounding, packed=packed,
              fill_holes=cfg.fill_holes_mm)
    need = estimate_memory(grid, npix, **kw)
    limit = cfg.max_memory_gb * 2 ** 30
    if need <= limit:
        return
    extent = grid.spacing * (np.array(grid.size) - 1)
    what = (f"a {grid.size[0]}x{grid.size[1]}x{grid.size[2]} grid at spacing "
            f"{', '.join(f'{s:.3g}' for s in grid.spacing)} mm would need about {need / 2 ** 30:.2f} GiB, "
            f"over the {cfg.max_memory_gb:g} GiB limit")
    sp = grid.spacing
    for _ in range(200):  # smallest isotropic scale-up of the spacing that fits (5 % steps)
        sp = sp * 1.05
        g = Grid(grid.origin, sp, grid.direction, tuple(int(n) for n in np.ceil(extent / sp - 1e-9) + 1))
        if estimate_memory(g, npix, **kw) <= limit:
            suggest = ", ".join(f"{s:.2f}" for s in np.ceil(sp * 100) / 100)
            raise ResourceError(f"{what}; a spacing of {suggest} mm would fit (or raise max_memory_gb)", path=path)
        if g.n_voxels == 1:
            break
    raise ResourceError(f"{what}, and no coarser spacing fits either; raise max_memory_gb", path=path)


def _fill_holes(image: np.ndarray, coverage: np.ndarray, grid: Grid, fill_mm: float) -> np.ndarray:
    half = np.rint(fill_mm / grid.spacing).astype(int)[::-1]  # (z, y, x) half-widths in voxels
    if fill_mm <= 0 or not half.any():
        return image
    return fill_holes(image, coverage, half)


def _field(field, frames, path) -> np.ndarray:
    if field is None:
        return detect_field(frames, path=path)
    f = np.asarray(field, dtype=bool)
    if f.shape != frames.shape[1:]:
        raise SweepError(f"field must be {frames.shape[1:]}, got {f.shape}", path=path)
    field_outline(f)  # raises on an empty field
    return f


def pixel_maps(poses: np.ndarray, spacing, image_affine) -> tuple[np.ndarray, tuple[float, float]]:
    """(T, 4, 4) maps and (sx', sy') such that ``maps[t] @ diag(sx', sy', 1, 1)`` is the pixel ->
    world map ``poses[t] @ image_affine @ diag(sx, sy, 1, 1)``, in the form the engine takes.

    Without an ``image_affine`` these are ``poses`` and the spacing. With one, the maps are not
    rigid, and the spacing is scaled by the affine's smallest singular value k <= 1 (the maps by
    1 / k): pixels under the affine are then no closer than (sx', sy') apart, which keeps the
    engine's bound on pixels per voxel (:func:`.engine.packable`) a true bound."""
    sx, sy = (float(v) for v in spacing)
    if image_affine is None:
        return poses, (sx, sy)
    a = check_image_affine(image_affine)
    k = min(1.0, float(np.linalg.svd(a[:3, :2], compute_uv=False).min()))
    return poses @ a @ np.diag([1.0 / k, 1.0 / k, 1.0, 1.0]), (sx * k, sy * k)


def _fit_grid(sweep, poses, maps, spacing, field, cfg: CompoundConfig) -> Grid:
    """:func:`grid_for_sweep` for pixel maps that are not rigid: the box around every field pixel
    as ``maps`` place it, axes from the rigid ``poses`` (``grid_for_sweep`` takes rigid poses only)."""
    if not (math.isfinite(cfg.margin_mm) and cfg.margin_mm >= 0):
        raise GeometryError(f"margin_mm must be >= 0, got {cfg.margin_mm!r}")
    sp = resolve_spacing(cfg.spacing_mm, sweep.spacing)
    rc = field_outline(field)
    local = np.stack([rc[:, 1] * spacing[0], rc[:, 0] * spacing[1], np.zeros(len(rc)), np.ones(len(rc))], 1)
    world = (maps[:, :3, :] @ local.T).transpose(0, 2, 1).reshape(-1, 3)
    direction = average_rigid(poses)[:3, :3] if cfg.oriented else np.eye(3)
    along = world @ direction
    lo = along.min(axis=0) - cfg.margin_mm
    hi = along.max(axis=0) + cfg.margin_mm
    size = np.ceil((hi - lo) / sp - 1e-9).astype(np.int64) + 1
    return Grid(origin=direction @ lo, spacing=sp, direction=direction, size=tuple(int(n) for n in size))


def compound(sweep, poses=None, *, config: CompoundConfig | None = None, grid: Grid | None = None,
             progress=None) -> Volume:
    """Reconstruct a volume from a tracked sweep.

    Args:
        sweep: :class:`dc2core.sweep.Sweep`; its ``frames`` (T, H, W), pixel ``spacing`` (sx, sy) mm,
            ``field`` (H, W) bool and ``image_affine`` are used. Only field pixels are pasted;
            without a field, the fan found by :func:`dc2core.field.detect_field` (the network's
            preprocessing finds the same one).
        poses: (T, 4, 4) rigid ``frame_to_world`` mm; default ``sweep.poses``. The sweep's
            ``image_affine`` applies to these poses too (it is a property of the image frame).
        config: :class:`CompoundConfig` (default: its defaults).
        grid: target grid; default :func:`grid_for_sweep` with the config's spacing/orientation.
        progress: optional :class:`dc2core.progress.Progress`.

    Returns:
        :class:`Volume` with ``image`` and ``coverage`` (nz, ny, nx) float32 on ``grid``.

    Raises:
        SweepError: no tracking, or poses that do not fit the frames.
        ResourceError: the grid would not fit in ``config.max_memory_gb``.
    """
    cfg = config or CompoundConfig()
    path = sweep.meta.get("source")
    if poses is None:
        if sweep.poses is None:
            raise SweepError("compounding needs tracked poses, and this sweep has no tracking", path=path)
        poses = sweep.poses
    poses = check_rigid(poses, what="frame pose", path=path)
    if poses.shape != (sweep.n_frames, 4, 4):
        raise SweepError(f"poses must be ({sweep.n_frames}, 4, 4) for {sweep.n_frames} frames, got {poses.shape}", path=path)
    field = _field(sweep.field, sweep.frames, path)
    affine = getattr(sweep, "image_affine", None)
    maps, pix = pixel_maps(poses, sweep.spacing, affine)
    if grid is None and affine is None:
        grid = grid_for_sweep(sweep, poses, spacing=cfg.spacing_mm, oriented=cfg.oriented, field=field,
                              margin_mm=cfg.margin_mm)
    elif grid is None:
        grid = _fit_grid(sweep, poses, maps, pix, field, cfg)
    elif not isinstance(grid, Grid):
        raise GeometryError(f"grid must be a dc2core.compounding.Grid, got {type(grid).__name__}")
    packed = cfg.interpolation == "nearest" and packable(sweep.frames, pix, grid)
    _check_memory(grid, int(field.sum()), cfg, packed, path)
    image, coverage = splat(sweep.frames, pix, maps, grid, field, interpolation=cfg.interpolation,
                            compounding=cfg.compounding, progress=progress)
    if cfg.fill_holes_mm > 0:
        image = _fill_holes(image, coverage, grid, cfg.fill_holes_mm)
    return Volume(image=image, coverage=coverage, grid=grid, field=field)


def compound_masks(masks_or_probs, poses, grid: Grid, spacing, *, field=None, threshold: float = 0.5,
                   largest_component: bool = False, close_holes: bool = True,
                   max_memory_gb: float = 8.0, frame_shape=None, image_affine=None) -> np.ndarray:
    """Per-frame masks or probabilities -> a uint8 labelmap (1 = prostate) on ``grid``.

    The masks are compounded as floats (trilinear splat, weighted mean), giving a probability per
    voxel; voxels with a mean >= ``threshold`` are 1. ``close_holes`` then closes one-voxel gaps
    (3D binary closing with a 3x3x3 cross) and fills enclosed holes (3D ``binary_fill_holes``);
    ``largest_component`` keeps the largest 26-connected component.

    Only the box of voxels that pixels at or above ``threshold`` can reach is computed (a voxel's
    mean is a weighted mean of the pixels reaching it, so it reaches the threshold only where one
    of them does), with the morphology on that box plus a margin: the same labelmap as
    compounding the whole grid, at the cost of the prostate's box instead of the sweep's.

    Args:
        masks_or_probs: (T, H, W) uint8 labelmaps (nonzero = inside) or float probabilities in [0, 1];
            with ``frame_shape``, (T, h, w) float probabilities at a lower resolution (e.g. the
            network's) that stand for the (H, W) frames: each frame pixel takes their bilinear
            interpolation (as ``cv2.resize`` would give it), computed in the splat itself.
        poses: (T, 4, 4) ``frame_to_world`` mm.
        grid: the volume's :class:`Grid` (the labelmap lands on the identical grid).
        spacing: (sx, sy) mm pixel spacing of the (H, W) frames.
        field: optional (H, W) bool; pixels outside are not pasted (default: every pixel).
        frame_shape: (H, W) of the frames when the values are at a lower resolution.
        image_affine: the sweep's ``image_affine`` (4, 4) or None; pass it so that the labelmap
            lands where :func:`compound` put the image.

    Returns:
        (nz, ny, nx) uint8.
    """
    from .engine import bilinear_tables, index_boxes, splat_linear_box

    m = np.asarray(masks_or_probs)
    if m.ndim != 3:
        raise SweepError(f"masks must be (T, H, W), got shape {m.shape}")
    if m.dtype == np.uint8 or m.dtype == bool:
        if frame_shape is not None:
            raise SweepError("low-resolution values (frame_shape given) must be float probabilities, not masks")
        vals = m.view(np.uint8) if m.dtype == bool else (m if m.max(initial=0) <= 1 else (m > 0).view(np.uint8))
    else:
        vals = np.asarray(m, dtype=np.float32)
        if not np.isfinite(vals).all() or vals.min(initial=0) < 0 or vals.max(initial=0) > 1:
            raise SweepError("mask probabilities must be finite values in [0, 1]")
    full = tuple(int(n) for n in (frame_shape if frame_shape is not None else m.shape[1:]))
    if len(full) != 2 or min(full) < 1:
        raise SweepError(f"frame_shape must be (H, W), got {frame_shape!r}")
    poses = check_rigid(poses, what="frame pose")
    if poses.shape != (m.shape[0], 4, 4):
        raise SweepError(f"poses must be ({m.shape[0]}, 4, 4) for {m.shape[0]} masks, got {poses.shape}")
    sp = tuple(float(s) for s in np.ravel(spacing))
    if len(sp) != 2 or not all(np.isfinite(s) and s > 0 for s in sp):
        raise SweepError(f"spacing must be two positive mm values (sx, sy), got {spacing!r}")
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold must be in (0, 1], got {threshold!r}")
    if field is None:
        fld = np.ones(full, dtype=bool)
    else:
        fld = np.asarray(field, dtype=bool)
        if fld.shape != full:
            raise SweepError(f"field must be {full}, got {fld.shape}")
        field_outline(fld)  # raises on an empty field
    if image_affine is not None:  # pixel (i, j) -> poses @ image_affine @ (j sx, i sy, 0, 1): the maps below
        poses = poses @ check_image_affine(image_affine)  # take any affine frame_to_world
    label = np.zeros(grid.shape, np.uint8)
    box = _reach_box(vals, threshold, fld, poses, sp, grid, frame_shape, bilinear_tables, index_boxes)
    if box is None:
        return label
    lo, hi = box
    n = np.array(grid.size, np.int64)
    sub = Grid(grid.to_world(lo), grid.spacing, grid.direction, tuple(int(v) for v in hi - lo))
    cfg = CompoundConfig(interpolation="linear", fill_holes_mm=0.0, max_memory_gb=max_memory_gb)
    _check_memory(sub, int(fld.sum()), cfg, False, None)
    prob, weight = splat_linear_box(vals, sp, poses, grid, fld, lo, hi, frame_shape=frame_shape)
    inside = (prob >= threshold) & (weight > 0)
    del prob, weight
    # the morphology's box: two voxels beyond the reach (closing moves nothing farther), inside
    # the one-voxel zero border the whole-grid closing pads with
    clo, chi = np.maximum(lo - 2, -1), np.minimum(hi + 2, n + 1)
    crop = np.zeros(tuple(int(v) for v in (chi - clo)[::-1]), bool)
    o = lo - clo
    crop[o[2]:o[2] + inside.shape[0], o[1]:o[1] + inside.shape[1], o[0]:o[0] + inside.shape[2]] = inside
    from .morphology import close6, fill_holes6, largest26  # scipy.ndimage's results, compiled

    if close_holes and crop.any():
        crop = fill_holes6(close6(crop))
    if largest_component and crop.any():
        crop = largest26(crop)
    a, b = np.maximum(clo, 0), np.minimum(chi, n)  # the crop's part on the grid
    label[a[2]:b[2], a[1]:b[1], a[0]:b[0]] = crop[a[2] - clo[2]:b[2] - clo[2], a[1] - clo[1]:b[1] - clo[1],
                                                  a[0] - clo[0]:b[0] - clo[0]]
    return label


def _reach_box(vals, threshold, field, poses, spacing, grid, frame_shape, bilinear_tables, index_boxes):
    """(lo, hi) int (3,) voxel bounds (i, j, k) of the voxels whose mean can reach ``threshold``
    (some pixel reaching them is >= it), or None when no pixel is. Per frame, the rectangle of
    such pixels (at low resolution: of the frame pixels whose interpolation stencil touches one),
    within the field's bounding rectangle, is mapped to the grid; a pixel at continuous index x
    reaches voxels floor(x) and floor(x) + 1."""
    from .engine import frame_to_index_affines

    t = vals.shape[0]
    rows_any = np.empty((t, vals.shape[1]), bool)
    cols_any = np.empty((t, vals.shape[2]), bool)
    for s in range(0, t, 64):  # in chunks: no (T, H, W) temporary
        # masks are 0/1; probabilities: a hair below the threshold, against the rounding of the
        # kernel's interpolation
        hot = vals[s:s + 64] if vals.dtype == np.uint8 else vals[s:s + 64] >= threshold - 1e-6
        rows_any[s:s + 64], cols_any[s:s + 64] = hot.any(axis=2), hot.any(axis=1)
    frames = np.flatnonzero(rows_any.any(axis=1))
    if frames.size == 0:
        return None
    fr = np.flatnonzero(field.any(axis=1))
    fc = np.flatnonzero(field.any(axis=0))

    def span(any_small, n_full, fmin, fmax):
        first = np.argmax(any_small, axis=1)
        last = any_small.shape[1] - 1 - np.argmax(any_small[:, ::-1], axis=1)
        if frame_shape is None:
            a, b = first, last
        else:  # full pixels whose stencil (i0, i1) touches [first, last]
            i0, i1, _ = bilinear_tables(any_small.shape[1], n_full)
            a = np.searchsorted(i1, first, side="left")
            b = np.searchsorted(i0, last, side="right") - 1
        return np.stack([np.maximum(a, fmin), np.minimum(b, fmax)], 1)

    h_full, w_full = field.shape
    rows = span(rows_any[frames], h_full, fr[0], fr[-1])
    cols = span(cols_any[frames], w_full, fc[0], fc[-1])
    ok = (rows[:, 0] <= rows[:, 1]) & (cols[:, 0] <= cols[:, 1])
    if not ok.any():
        return None
    aff = frame_to_index_affines(poses[frames[ok]], spacing, grid)
    blo, bhi = index_boxes(aff, rows[ok], cols[ok])
    n = np.array(grid.size, np.int64)
    lo = np.clip(np.floor(blo.min(axis=0) - 1e-6), 0, n).astype(np.int64)  # margin: rounding
    hi = np.clip(np.floor(bhi.max(axis=0) + 1e-6) + 2, 0, n).astype(np.int64)
    if (hi <= lo).any():
        return None
    return lo, hi
