"""compound_masks: the box-limited computation equals compounding the whole grid, and
network-resolution probabilities (``frame_shape=``) equal their full-frame resize."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dc2core.compounding import compound_masks, grid_for_sweep
from dc2core.compounding.engine import bilinear_tables, splat, splat_linear_box
from dc2core.errors import SweepError

from test_compounding import sphere_sweep


def whole_grid_labelmap(vals, poses, grid, spacing, field, largest_component):
    """The labelmap as computed before the box: splat on the whole grid, morphology on all of it."""
    v = (vals > 0).astype(np.float32) if vals.dtype == np.uint8 else vals.astype(np.float32)
    fld = np.ones(v.shape[1:], bool) if field is None else field
    prob, weight = splat(v, spacing, poses, grid, fld, interpolation="linear")
    label = (prob >= 0.5) & (weight > 0)
    padded = ndimage.binary_closing(np.pad(label, 1), structure=ndimage.generate_binary_structure(3, 1))
    label = ndimage.binary_fill_holes(padded)[1:-1, 1:-1, 1:-1]
    if largest_component:
        lab, n = ndimage.label(label, structure=np.ones((3, 3, 3), bool))
        if n > 1:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            label = lab == int(np.argmax(sizes))
    return label.astype(np.uint8)


@pytest.mark.parametrize("fan", [False, True])
@pytest.mark.parametrize("largest", [False, True])
def test_masks_give_exactly_the_whole_grid_labelmap(fan, largest):
    sweep, poses = sphere_sweep(t=30, step=0.4, fan=fan)
    m = sweep.masks.copy()
    m[:, :4, :5] = 1  # a second blob at the frames' corner: at the grid's border
    m[::3, 30:33, 40:44] = 0  # holes to close
    grid = grid_for_sweep(sweep, poses, spacing=0.45, margin_mm=0.0)
    ref = whole_grid_labelmap(m, poses, grid, sweep.spacing, sweep.field, largest)
    lab = compound_masks(m, poses, grid, sweep.spacing, field=sweep.field, largest_component=largest)
    assert lab.dtype == np.uint8 and lab.shape == grid.shape
    assert ref.sum() > 0 and np.array_equal(lab, ref)


def test_box_splat_is_the_whole_splat_cropped():
    sweep, poses = sphere_sweep(t=20)
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    probs = np.clip(sweep.masks * 0.8 + 0.1, 0, 1).astype(np.float32)
    full_v, full_w = splat(probs, sweep.spacing, poses, grid, np.ones(sweep.shape, bool), interpolation="linear")
    lo, hi = np.array([3, 2, 5]), np.array([grid.size[0] - 4, grid.size[1], grid.size[2] - 1])
    v, w = splat_linear_box(probs, sweep.spacing, poses, grid, np.ones(sweep.shape, bool), lo, hi)
    box = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
    assert np.array_equal(v, full_v[box]) and np.array_equal(w, full_w[box])


def test_bilinear_tables_follow_cv2():
    import cv2

    rng = np.random.default_rng(0)
    small = rng.random((7, 9)).astype(np.float32)
    for big in ((7, 9), (20, 31), (61, 80), (5, 4)):
        i0, i1, wy = bilinear_tables(7, big[0])
        j0, j1, wx = bilinear_tables(9, big[1])
        mine = ((1 - wy)[:, None] * ((1 - wx) * small[i0][:, j0] + wx * small[i0][:, j1])
                + wy[:, None] * ((1 - wx) * small[i1][:, j0] + wx * small[i1][:, j1]))
        ref = cv2.resize(small, (big[1], big[0]), interpolation=cv2.INTER_LINEAR)
        assert np.allclose(mine, ref, atol=1e-5), big


@pytest.mark.parametrize("fan", [False, True])
def test_low_resolution_probabilities_equal_their_resize(fan):
    import cv2

    sweep, poses = sphere_sweep(t=30, step=0.4, fan=fan)
    h, w = sweep.shape
    small = np.stack([cv2.resize(m.astype(np.float32), (16, 12), interpolation=cv2.INTER_AREA) for m in sweep.masks])
    small = np.clip(small * 0.9 + 0.04, 0, 1).astype(np.float32)
    full = np.stack([cv2.resize(s, (w, h), interpolation=cv2.INTER_LINEAR) for s in small])
    grid = grid_for_sweep(sweep, poses, spacing=0.4)
    ref = compound_masks(np.clip(full, 0, 1), poses, grid, sweep.spacing, field=sweep.field, largest_component=True)
    lab = compound_masks(small, poses, grid, sweep.spacing, field=sweep.field, largest_component=True,
                         frame_shape=(h, w))
    assert ref.sum() > 1000
    # float32 (cv2) and float64 (the splat) interpolation: at most a voxel or two on the threshold
    assert (lab != ref).sum() <= max(2, ref.sum() // 5000)


def test_nothing_above_the_threshold_gives_an_empty_labelmap():
    sweep, poses = sphere_sweep(t=10)
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    lab = compound_masks(np.full(sweep.frames.shape, 0.3, np.float32), poses, grid, sweep.spacing)
    assert lab.shape == grid.shape and not lab.any()
    assert not compound_masks(np.zeros((10, 4, 5), np.float32), poses, grid, sweep.spacing,
                              frame_shape=sweep.shape).any()


def test_low_resolution_errors():
    sweep, poses = sphere_sweep(t=10)
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    with pytest.raises(SweepError, match="float probabilities"):
        compound_masks(sweep.masks, poses, grid, sweep.spacing, frame_shape=sweep.shape)
    with pytest.raises(SweepError, match="field must be"):
        compound_masks(np.zeros((10, 4, 5), np.float32), poses, grid, sweep.spacing, frame_shape=sweep.shape,
                       field=np.ones((4, 5), bool))
    with pytest.raises(SweepError, match="frame_shape"):
        compound_masks(np.zeros((10, 4, 5), np.float32), poses, grid, sweep.spacing, frame_shape=(4,))


def test_hole_filling_allocates_what_the_memory_estimate_says():
    import tracemalloc

    from dc2core.compounding import holes as kernels

    sweep, poses = sphere_sweep(t=40, step=0.6)
    grid = grid_for_sweep(sweep, poses, spacing=0.15)
    image, coverage = splat(sweep.frames, sweep.spacing, poses, grid, np.ones(sweep.shape, bool))
    half = np.rint(0.5 / grid.spacing).astype(int)[::-1]
    small = 4 * grid.shape[1] * grid.shape[2] * 16  # a ring a few slices deep: the sums are not whole-grid
    assert kernels.fill_work_bytes(grid.shape, half, small) < image.nbytes
    kernels.fill_holes(image.copy(), coverage, half, small)  # compiled before measuring
    tracemalloc.start()
    kernels.fill_holes(image, coverage, half, small)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak <= kernels.fill_work_bytes(grid.shape, half, small) + (1 << 20)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_morphology_equals_scipy(seed):
    from dc2core.compounding.morphology import close6, fill_holes6, largest26

    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(1, 14, 3))
    mask = ndimage.binary_opening(rng.random(shape) < rng.uniform(0.3, 0.7)) | (rng.random(shape) < 0.05)
    cross = ndimage.generate_binary_structure(3, 1)
    assert np.array_equal(close6(mask), ndimage.binary_closing(mask, structure=cross))
    assert np.array_equal(fill_holes6(mask), ndimage.binary_fill_holes(mask))
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    assert np.array_equal(largest26(mask), lab == int(np.argmax(sizes)) if n else np.zeros_like(mask))
    shell = np.ones((7, 8, 9), bool)
    shell[2:5, 2:6, 3:6] = False  # an enclosed cavity is filled; one touching the border is not
    shell[0, 4, 4] = False
    assert fill_holes6(shell)[3, 3, 4] and not fill_holes6(shell)[0, 4, 4]
    two = np.zeros((5, 5, 5), bool)
    two[0, 0, 0], two[4, 4, 4] = True, True  # a tie: the first in raster order wins, as with scipy
    assert largest26(two)[0, 0, 0] and not largest26(two)[4, 4, 4]


@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (1e-3, 0.0), (1e4, -5e3)])
def test_fixed_point_hole_filling_for_any_value_range(scale, offset):
    """Hole filling sums in fixed point: small, large and negative intensities (float frames)
    still give the normalised box filter."""
    from dc2core.compounding import holes as kernels

    rng = np.random.default_rng(7)
    shape = (9, 11, 13)
    coverage = (rng.random(shape) < 0.3).astype(np.float32)
    image = np.where(coverage > 0, rng.random(shape) * 255 * scale + offset, 0).astype(np.float32)
    half = (2, 1, 3)
    size = tuple(2 * h + 1 for h in half)
    hit = coverage > 0
    den = ndimage.uniform_filter(hit.astype(np.float64), size=size, mode="constant")
    num = ndimage.uniform_filter(image.astype(np.float64) * hit, size=size, mode="constant")
    ref = image.astype(np.float64)
    hole = ~hit & (den > 1e-9)
    ref[hole] = num[hole] / den[hole]
    out = kernels.fill_holes(image.copy(), coverage, half)
    assert np.allclose(out, ref, rtol=1e-6, atol=1e-6 * max(abs(offset), 255 * scale))
    assert np.array_equal(out[hit], image[hit]) and (out[~hit & (den < 1e-9)] == 0).all()
