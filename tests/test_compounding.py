"""Tracked compounding: known-answer geometry (an oblique sphere phantom), modes, masks, errors."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dc2core.compounding import CompoundConfig, Grid, Volume, compound, compound_masks, grid_for_sweep
from dc2core.errors import GeometryError, ResourceError, SweepError
from dc2core.geometry import params_to_matrix
from dc2core.sweep import Sweep

CENTRE = np.array([12.0, -7.0, 31.0])  # world mm
RADIUS = 6.0
SX, SY = 0.25, 0.35  # non-square pixels


def sphere_sweep(t=70, h=60, w=80, step=0.3, base=(-3.0, 4.0, 2.0, 25.0, -35.0, 60.0), fan=False):
    """A sweep through a sphere, placed obliquely: frame k is ``B @ shift(0, 0, (k - t/2) step)``.

    ``B`` puts the centre of the middle frame at CENTRE. Pixels inside the sphere are 200, outside
    50 (outside a fan: 0). Returns (sweep, poses).
    """
    b = params_to_matrix(np.array(base))
    # put the middle frame's pixel-centre (w/2, h/2) at the sphere centre
    mid = np.array([(w - 1) / 2 * SX, (h - 1) / 2 * SY, 0.0])
    b[:3, 3] = CENTRE - b[:3, :3] @ mid
    poses = np.repeat(b[None], t, axis=0)
    for k in range(t):
        poses[k, :3, 3] = b[:3, 3] + b[:3, 2] * (k - (t - 1) / 2) * step
    rows, cols = np.mgrid[0:h, 0:w]
    local = np.stack([cols * SX, rows * SY, np.zeros_like(rows, dtype=float), np.ones_like(rows, dtype=float)], -1)
    world = np.einsum("tij,hwj->thwi", poses[:, :3], local)
    inside = np.linalg.norm(world - CENTRE, axis=-1) <= RADIUS
    frames = np.where(inside, 200, 50).astype(np.uint8)
    field = None
    if fan:
        field = np.abs(cols - (w - 1) / 2) <= 0.3 * rows + 8
        frames = frames * field[None]
    return Sweep(frames=frames, spacing=(SX, SY), poses=poses, masks=inside.astype(np.uint8), field=field), poses


def world_centroid(mask: np.ndarray, grid: Grid) -> np.ndarray:
    k, j, i = np.nonzero(mask)
    return grid.to_world(np.stack([i, j, k], 1).mean(0))


@pytest.mark.parametrize("interpolation", ["nearest", "linear"])
@pytest.mark.parametrize("oriented", [True, False])
def test_sphere_comes_back_at_its_place(interpolation, oriented):
    sweep, poses = sphere_sweep()
    vol = compound(sweep, config=CompoundConfig(interpolation=interpolation, oriented=oriented, spacing_mm=0.4))
    assert vol.image.shape == vol.grid.shape == vol.coverage.shape
    assert vol.image.dtype == np.float32 and vol.coverage.dtype == np.float32
    assert vol.field.shape == sweep.shape and vol.field.dtype == bool  # the field pasted, for the report
    inside = vol.image > 125
    c = world_centroid(inside, vol.grid)
    assert np.linalg.norm(c - CENTRE) < 0.4  # within a voxel
    vol_mm3 = inside.sum() * vol.grid.voxel_volume_mm3
    assert vol_mm3 == pytest.approx(4 / 3 * np.pi * RADIUS ** 3, rel=0.08)


def test_oriented_grid_is_tight_and_aligned():
    sweep, poses = sphere_sweep()
    g = grid_for_sweep(sweep, poses, spacing=0.5)
    a = grid_for_sweep(sweep, poses, spacing=0.5, oriented=False)
    assert np.allclose(g.direction, poses[0, :3, :3], atol=1e-9)
    assert np.allclose(a.direction, np.eye(3))
    assert g.n_voxels < 0.5 * a.n_voxels
    # every field pixel lies inside the box (with the margin)
    h, w = sweep.shape
    corners = np.array([[0, 0, 0, 1], [(w - 1) * SX, 0, 0, 1], [0, (h - 1) * SY, 0, 1], [(w - 1) * SX, (h - 1) * SY, 0, 1]])
    world = np.einsum("tij,cj->tci", poses[:, :3], corners).reshape(-1, 3)
    for grid in (g, a):
        idx = grid.to_index(world)
        assert (idx >= 1.0 / 0.5 - 1e-6).all() and (idx <= np.array(grid.size) - 1 - 2 + 1e-6).all()


def test_default_spacing_is_mean_pixel_spacing():
    sweep, poses = sphere_sweep(t=5)
    assert np.allclose(grid_for_sweep(sweep, poses).spacing, (SX + SY) / 2)
    assert np.allclose(grid_for_sweep(sweep, poses, spacing=(0.3, 0.4, 0.5)).spacing, (0.3, 0.4, 0.5))


def test_single_pixel_lands_in_its_voxel_and_linear_weights_sum_to_one():
    frames = np.zeros((1, 2, 2), np.uint8)
    frames[0, 1, 1] = 100  # pixel at (1*sx, 1*sy, 0) in its frame
    pose = params_to_matrix([2.0, 3.0, 4.0, 0, 0, 0])[None]
    field = np.zeros((2, 2), bool)
    field[1, 1] = True
    sweep = Sweep(frames=frames, spacing=(1.0, 1.0), poses=pose, field=field)
    grid = Grid(origin=np.zeros(3), spacing=np.ones(3), direction=np.eye(3), size=(6, 6, 6))
    v = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=0))
    assert v.coverage.sum() == 1 and v.coverage[4, 4, 3] == 1 and v.image[4, 4, 3] == 100
    grid2 = Grid(origin=np.full(3, 0.25), spacing=np.ones(3), direction=np.eye(3), size=(6, 6, 6))
    lin = compound(sweep, grid=grid2, config=CompoundConfig(interpolation="linear", fill_holes_mm=0))
    assert lin.coverage.sum() == pytest.approx(1.0)
    assert np.count_nonzero(lin.coverage) == 8
    # the pixel (3, 4, 4) mm is at index (2.75, 3.75, 3.75): corners (2..3, 3..4, 3..4)
    assert lin.coverage[3, 3, 2] == pytest.approx(0.25 ** 3)
    assert lin.coverage[4, 4, 3] == pytest.approx(0.75 ** 3)
    assert np.allclose(lin.image[lin.coverage > 0], 100)


def test_pixels_outside_the_grid_are_dropped():
    sweep, poses = sphere_sweep(t=10)
    full = grid_for_sweep(sweep, poses, spacing=0.5)
    half = Grid(full.origin, full.spacing, full.direction, (full.size[0] // 2, full.size[1], full.size[2]))
    a = compound(sweep, grid=full, config=CompoundConfig(fill_holes_mm=0))
    b = compound(sweep, grid=half, config=CompoundConfig(fill_holes_mm=0))
    assert np.array_equal(b.coverage, a.coverage[:, :, : half.size[0]])
    assert np.array_equal(b.image, a.image[:, :, : half.size[0]])
    for interp in ("nearest", "linear"):
        c = compound(sweep, grid=half, config=CompoundConfig(interpolation=interp, fill_holes_mm=0))
        assert np.isfinite(c.image).all()


def test_mean_max_and_float_frames_agree():
    sweep, poses = sphere_sweep(t=20)
    cfg = dict(spacing_mm=0.5, fill_holes_mm=0)
    a = compound(sweep, config=CompoundConfig(**cfg))
    f = compound(sweep.with_(frames=sweep.frames.astype(np.float32)), config=CompoundConfig(**cfg))
    assert np.array_equal(a.coverage, f.coverage)
    assert np.allclose(a.image, f.image, atol=1e-4)
    m = compound(sweep, config=CompoundConfig(compounding="max", **cfg))
    assert (m.image >= a.image - 1e-4).all() and set(np.unique(m.image)) <= {0, 50, 200}
    lm = compound(sweep, config=CompoundConfig(compounding="max", interpolation="linear", **cfg))
    assert set(np.unique(lm.image)) <= {0, 50, 200}


def test_deterministic():
    sweep, _ = sphere_sweep(t=20)
    cfg = CompoundConfig(interpolation="linear", spacing_mm=0.5)
    a, b = compound(sweep, config=cfg), compound(sweep, config=cfg)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.coverage, b.coverage)


def test_fan_field_only_pastes_field_pixels():
    sweep, poses = sphere_sweep(t=15, fan=True)
    v = compound(sweep, config=CompoundConfig(spacing_mm=0.5, fill_holes_mm=0))
    assert v.coverage.sum() == sweep.field.sum() * sweep.n_frames
    # without a stored field, the nonzero pixels are detected: here the same fan
    v2 = compound(sweep.with_(field=None), config=CompoundConfig(spacing_mm=0.5, fill_holes_mm=0))
    assert v2.coverage.sum() == v.coverage.sum()


def test_hole_filling_is_local():
    sweep, poses = sphere_sweep(t=12, step=1.2)  # frames 1.2 mm apart: gaps between them
    grid = grid_for_sweep(sweep, poses, spacing=0.3)
    raw = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=0))
    filled = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=0.6))
    assert np.array_equal(raw.coverage, filled.coverage)
    newly = (raw.coverage == 0) & (filled.image > 0)
    assert newly.any()
    from scipy import ndimage

    dist = ndimage.distance_transform_edt(raw.coverage == 0, sampling=grid.spacing[::-1])
    assert dist[newly].max() <= np.linalg.norm([0.6, 0.6, 0.6]) + 1e-6
    assert (filled.image[dist > 1.1] == 0).all()


def test_memory_limit_refuses_naming_a_spacing():
    sweep, poses = sphere_sweep(t=10)
    with pytest.raises(ResourceError, match=r"a spacing of [0-9.]+, [0-9.]+, [0-9.]+ mm would fit"):
        compound(sweep, config=CompoundConfig(spacing_mm=0.05, max_memory_gb=0.2))


def test_errors():
    sweep, poses = sphere_sweep(t=4)
    with pytest.raises(SweepError, match="no tracking"):
        compound(sweep.with_(poses=None))
    with pytest.raises(SweepError):
        compound(sweep, poses[:2])
    with pytest.raises(ValueError):
        CompoundConfig(interpolation="cubic")
    with pytest.raises(ValueError):
        CompoundConfig(fill_holes_mm=50)
    with pytest.raises(GeometryError):
        Grid(origin=np.zeros(3), spacing=np.ones(3), direction=np.diag([1.0, 1.0, -1.0]), size=(2, 2, 2))
    with pytest.raises(SweepError, match="empty"):
        compound(sweep.with_(field=np.zeros(sweep.shape, bool)))


@pytest.mark.parametrize("kind", ["masks", "probs"])
def test_compound_masks_sphere(kind):
    sweep, poses = sphere_sweep()
    vol = compound(sweep, config=CompoundConfig(spacing_mm=0.4))
    m = sweep.masks if kind == "masks" else np.clip(sweep.masks * 0.9 + 0.05, 0, 1).astype(np.float32)
    lab = compound_masks(m, poses, vol.grid, sweep.spacing, largest_component=True)
    assert lab.dtype == np.uint8 and lab.shape == vol.grid.shape and set(np.unique(lab)) == {0, 1}
    assert np.linalg.norm(world_centroid(lab > 0, vol.grid) - CENTRE) < 0.4
    cc = lab.sum() * vol.grid.voxel_volume_mm3 / 1000
    assert cc == pytest.approx(4 / 3 * np.pi * RADIUS ** 3 / 1000, rel=0.08)


def test_compound_masks_largest_component_and_errors():
    sweep, poses = sphere_sweep(t=20)
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    m = sweep.masks.copy()
    m[:, :3, :3] = 1  # a small separate blob
    both = compound_masks(m, poses, grid, sweep.spacing)
    one = compound_masks(m, poses, grid, sweep.spacing, largest_component=True)
    assert both.sum() > one.sum() > 0
    with pytest.raises(SweepError):
        compound_masks(m.astype(np.float32) * 2, poses, grid, sweep.spacing)
    with pytest.raises(SweepError):
        compound_masks(m, poses[:3], grid, sweep.spacing)


def test_volume_hit_fraction():
    v = Volume(image=np.zeros((2, 2, 2), np.float32), coverage=np.array([1, 0, 0, 0, 2, 0, 0, 0], np.float32).reshape(2, 2, 2),
               grid=Grid(np.zeros(3), np.ones(3), np.eye(3), (2, 2, 2)))
    assert v.hit_fraction == 0.25


# torch flushes denormals process-wide (dc2core.runtime), so no subnormal floats here
angles = st.floats(-179, 179, allow_subnormal=False)

@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(-50, 50, allow_subnormal=False), st.floats(-50, 50, allow_subnormal=False), st.floats(-50, 50, allow_subnormal=False), angles, st.floats(-89, 89, allow_subnormal=False), angles),
       st.tuples(angles, st.floats(-89, 89, allow_subnormal=False), angles),
       st.tuples(st.floats(0.2, 2.0, allow_subnormal=False), st.floats(0.2, 2.0, allow_subnormal=False), st.floats(0.2, 2.0, allow_subnormal=False)),
       st.integers(0, 3), st.integers(0, 4))
def test_property_pixel_lands_at_rounded_index(pose, rot, spacing, row, col):
    """Any pose, any oriented anisotropic grid: a pixel's hit is the voxel nearest its world point."""
    frames = np.zeros((1, 4, 5), np.uint8)
    frames[0, row, col] = 7
    field = frames[0] > 0
    sweep = Sweep(frames=frames, spacing=(0.3, 0.7), poses=params_to_matrix(np.array(pose))[None], field=field)
    world = sweep.poses[0] @ np.array([col * 0.3, row * 0.7, 0.0, 1.0])
    direction = params_to_matrix(np.array([0, 0, 0, *rot]))[:3, :3]
    g0 = Grid(np.zeros(3), np.array(spacing), direction, (1, 1, 1))
    idx = g0.to_index(world[:3])
    frac = idx - np.floor(idx)
    if np.any(np.abs(frac - 0.5) < 1e-3):  # exactly between two voxels: either is right
        return
    origin = g0.to_world(np.round(idx) - 2)  # the hit voxel is (2, 2, 2)
    grid = Grid(origin, np.array(spacing), direction, (5, 5, 5))
    assert np.allclose(grid.to_index(grid.to_world([[1.5, 2.0, 3.25]])), [[1.5, 2.0, 3.25]])
    v = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=0))
    assert v.coverage.sum() == 1 and v.coverage[2, 2, 2] == 1 and v.image[2, 2, 2] == 7
    lin = compound(sweep, grid=grid, config=CompoundConfig(interpolation="linear", fill_holes_mm=0))
    assert lin.coverage.sum() == pytest.approx(1.0, abs=1e-5)
    k, j, i = np.nonzero(lin.coverage)
    centre = (np.stack([i, j, k], 1) * lin.coverage[k, j, i][:, None]).sum(0)
    assert np.allclose(grid.to_world(centre), world[:3], atol=1e-3)


# ---- the compiled engine against plain numpy references -----------------------------------------

def _oblique_case(seed=1, t=6, h=9, w=11):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(t, h, w), dtype=np.uint8)
    base = params_to_matrix(np.array([0.4, -0.3, 0.2, 20.0, -30.0, 50.0]))
    poses = np.repeat(base[None], t, axis=0)
    poses[:, :3, 3] += base[:3, 2][None] * (0.37 * np.arange(t))[:, None]
    field = np.ones((h, w), bool)
    field[0, :3] = False
    field[4, 5:8] = False  # two runs in one row
    direction = params_to_matrix(np.array([0, 0, 0, 10.0, 5.0, -15.0]))[:3, :3]
    # a grid that cuts through the frames, so some runs are partly outside
    grid = Grid(origin=np.array([-1.0, -1.0, -1.5]), spacing=np.array([0.45, 0.5, 0.55]), direction=direction,
                size=(7, 6, 8))
    return frames, poses, field, grid


def _pixel_indices(poses, spacing, field, grid):
    rows, cols = np.nonzero(field)
    local = np.stack([cols * spacing[0], rows * spacing[1], np.zeros(rows.size), np.ones(rows.size)], 1)
    world = np.einsum("tij,nj->tni", poses[:, :3], local)
    return grid.to_index(world.reshape(-1, 3)).reshape(poses.shape[0], -1, 3), rows, cols


def test_nearest_matches_a_numpy_reference_exactly():
    from dc2core.compounding.engine import splat

    sp = (0.3, 0.35)
    frames, poses, field, grid = _oblique_case()
    idx, rows, cols = _pixel_indices(poses, sp, field, grid)
    vals = frames[:, rows, cols].astype(np.float64)
    r = np.floor(idx + 0.5).astype(int)
    keep = ((r >= 0) & (r < np.array(grid.size))).all(-1)
    assert 0 < keep.mean() < 1  # some pixels inside, some outside
    nx, ny, nz = grid.size
    flat = (r[..., 2] * ny + r[..., 1]) * nx + r[..., 0]
    total = np.bincount(flat[keep], vals[keep], minlength=grid.n_voxels).reshape(grid.shape)
    count = np.bincount(flat[keep], minlength=grid.n_voxels).reshape(grid.shape)
    for frm in (frames, frames.astype(np.float32)):  # in-output float32 and float64 accumulators
        value, weight = splat(frm, sp, poses, grid, field)
        assert np.array_equal(weight, count.astype(np.float32))
        ref = np.where(count > 0, total / np.maximum(count, 1), 0)
        assert np.allclose(value, ref, rtol=1e-6, atol=0)
    mx, wmax = splat(frames, sp, poses, grid, field, compounding="max")
    best = np.zeros(grid.n_voxels)
    np.maximum.at(best, flat[keep], vals[keep])
    assert np.array_equal(wmax, count.astype(np.float32)) and np.array_equal(mx.ravel(), best)


def test_linear_matches_a_numpy_reference():
    from dc2core.compounding.engine import splat

    sp = (0.3, 0.35)
    frames, poses, field, grid = _oblique_case(seed=2)
    idx, rows, cols = _pixel_indices(poses, sp, field, grid)
    vals = frames[:, rows, cols].astype(np.float64).ravel()
    idx = idx.reshape(-1, 3)
    base = np.floor(idx).astype(int)
    frac = idx - base
    size = np.array(grid.size)
    num = np.zeros(grid.shape)
    den = np.zeros(grid.shape)
    best = np.full(grid.shape, -np.inf)
    for d in np.ndindex(2, 2, 2):
        c = base + np.array(d)
        wt = np.prod(np.where(np.array(d) == 1, frac, 1 - frac), axis=1)
        ok = ((c >= 0) & (c < size)).all(1) & ((base >= -1) & (base < size)).all(1)
        np.add.at(num, (c[ok, 2], c[ok, 1], c[ok, 0]), wt[ok] * vals[ok])
        np.add.at(den, (c[ok, 2], c[ok, 1], c[ok, 0]), wt[ok])
        pos = ok & (wt > 0)
        np.maximum.at(best, (c[pos, 2], c[pos, 1], c[pos, 0]), vals[pos])
    value, weight = splat(frames, sp, poses, grid, field, interpolation="linear")
    assert np.allclose(weight, den, rtol=1e-6, atol=1e-9)
    covered = den > 1e-6
    assert np.allclose(value[covered], (num / np.where(covered, den, 1))[covered], rtol=1e-5)
    mx, wmax = splat(frames, sp, poses, grid, field, interpolation="linear", compounding="max")
    assert np.allclose(wmax, den, rtol=1e-6, atol=1e-9)
    assert np.array_equal(mx[wmax > 0], best[wmax > 0].astype(np.float32))


@pytest.mark.parametrize("interpolation", ["nearest", "linear"])
@pytest.mark.parametrize("compounding", ["mean", "max"])
def test_every_mode_is_deterministic(interpolation, compounding):
    sweep, _ = sphere_sweep(t=15)
    cfg = CompoundConfig(interpolation=interpolation, compounding=compounding, spacing_mm=0.45)
    a, b = compound(sweep, config=cfg), compound(sweep, config=cfg)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.coverage, b.coverage)


def test_hole_filling_equals_the_normalised_box_filter():
    """The slab-wise filling at holes only gives what the whole-grid filter gives."""
    from scipy import ndimage

    sweep, poses = sphere_sweep(t=12, step=1.2)
    grid = grid_for_sweep(sweep, poses, spacing=0.3)
    raw = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=0))
    for fill in (0.6, 1.0):
        half = np.rint(fill / grid.spacing).astype(int)[::-1]
        hit = (raw.coverage > 0).astype(np.float64)
        size = tuple(2 * int(h) + 1 for h in half)
        den = ndimage.uniform_filter(hit, size=size, mode="constant")
        num = ndimage.uniform_filter(raw.image * hit, size=size, mode="constant")
        ref = raw.image.astype(np.float64)
        hole = (hit == 0) & (den > 1e-6)
        ref[hole] = num[hole] / den[hole]
        filled = compound(sweep, grid=grid, config=CompoundConfig(fill_holes_mm=fill))
        assert np.array_equal(filled.image > 0, ref > 0)
        assert np.allclose(filled.image, ref, rtol=1e-5, atol=1e-4)
        assert np.array_equal(filled.image[hit > 0], raw.image[hit > 0])
    # small slabs (several passes, skipped slabs) give the same result
    from dc2core.compounding.holes import fill_holes

    half = np.rint(1.0 / grid.spacing).astype(int)[::-1]
    one = fill_holes(raw.image.copy(), raw.coverage, half)
    many = fill_holes(raw.image.copy(), raw.coverage, half, slab_bytes=1)  # one slice a pass: the ring wraps many times
    assert np.array_equal(one, many)


def test_kernels_run_without_a_writable_cache(tmp_path):
    """A read-only install with no writable cache directory: the kernels still compile and run
    (numba's cache is then per process). Blocked with files where numba's cache directories
    would go, which holds even for root (who may write to read-only folders)."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "dc2core"
    pkg = tmp_path / "site" / "dc2core"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__", "weights", "*.pyc"))
    (pkg / "compounding" / "__pycache__").write_text("not a directory")
    (tmp_path / "blocker").write_text("not a directory")
    code = ("import numpy as np\n"
            "from dc2core.compounding import Grid\n"
            "from dc2core.compounding.engine import splat\n"
            "g = Grid(np.zeros(3), np.ones(3), np.eye(3), (3, 3, 3))\n"
            "v, w = splat(np.full((1, 1, 1), 7, np.uint8), (1.0, 1.0), np.eye(4)[None], g, np.ones((1, 1), bool))\n"
            "assert w.sum() == 1 and v[0, 0, 0] == 7\n"
            "import dc2core.compounding.kernels as k\n"
            "print(k.__file__, type(k.nearest_mean._cache).__name__)\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    blocked = str(tmp_path / "blocker" / "cache")
    env.update(HOME=blocked, XDG_CACHE_HOME=blocked, PYTHONPATH=str(pkg.parent), PYTHONDONTWRITEBYTECODE="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert str(pkg) in out.stdout and "NullCache" in out.stdout


@pytest.mark.parametrize("oriented", [True, False])
def test_slab_parallel_nearest_equals_one_thread(oriented):
    """threads=N cuts the grid into slabs, each written in the same order: identical bits."""
    from dc2core.compounding.engine import splat

    sweep, poses = sphere_sweep(t=30)
    grid = grid_for_sweep(sweep, poses, spacing=0.4, oriented=oriented)
    field = np.ones(sweep.shape, bool)
    one = splat(sweep.frames, sweep.spacing, poses, grid, field, threads=1)
    for n in (2, 3):
        many = splat(sweep.frames, sweep.spacing, poses, grid, field, threads=n, chunk_pixels=1)
        assert np.array_equal(one[0], many[0]) and np.array_equal(one[1], many[1])
