"""The zoomed second pass of the segmentation network (``dc2core.segmentation.predict.DEFAULT_ZOOM``):
when it runs, where its window goes, what it returns, and that frames at the training scale are
left as they were."""
from __future__ import annotations

import numpy as np
import pytest

from seg_testlib import disc_sweep
from dc2core.segmentation import new_segmentation_model, predict_probabilities
from dc2core.segmentation.predict import (MAX_ZOOM, MIN_ZOOM, REFERENCE_FRAME_MM, network_input, predict_frame_probabilities,
                                          reference_extent_mm, zoom_grid, zoom_window)


def test_the_zoom_is_the_frame_extent_over_the_training_extent():
    # 240 x 320 frames of a 0.514 mm pixel (the simulator's abdominal probe) against the bundled
    # reference (a 0.398 mm median pixel): 1.29 on both axes
    (zy, zx), grid = zoom_grid((240, 320), (0.514, 0.514), REFERENCE_FRAME_MM, 96)
    assert zy == pytest.approx(0.514 / 0.3983, rel=2e-3) and zx == pytest.approx(zy, rel=2e-3)
    assert grid == (124, 124)
    # per axis, never below 1: a tall narrow frame zooms rows only
    (zy, zx), grid = zoom_grid((480, 200), (0.35, 0.35), REFERENCE_FRAME_MM, 96)
    assert zx == 1.0 and zy == pytest.approx(168 / 95.6) and grid == (169, 96)
    # the training scale, or finer, or a zoom under MIN_ZOOM: one pass
    assert zoom_grid((240, 320), (0.398, 0.398), REFERENCE_FRAME_MM, 96) is None
    assert zoom_grid((240, 320), (0.3, 0.3), REFERENCE_FRAME_MM, 96) is None
    assert zoom_grid((240, 320), (0.398 * (MIN_ZOOM - 0.01), 0.398 * (MIN_ZOOM - 0.01)), REFERENCE_FRAME_MM, 96) is None
    # never finer than the frame's own pixels
    (zy, zx), grid = zoom_grid((120, 160), (2.0, 2.0), REFERENCE_FRAME_MM, 96)
    assert grid == (120, 160) and zy == pytest.approx(1.25)
    # at most MAX_ZOOM, whatever an implausibly coarse spacing says
    (zy, zx), grid = zoom_grid((480, 640), (1.0, 1.0), REFERENCE_FRAME_MM, 96)
    assert (zy, zx) == (MAX_ZOOM, MAX_ZOOM) and grid == (192, 192)


def test_the_reference_is_the_median_training_frame_of_the_simulator():
    """REFERENCE_FRAME_MM stands for the bundled model's training frames: 240 x 320 frames of
    probes drawn from the simulator's PROBE_RANGES."""
    from dc2core.simulate.probe import PROBE_RANGES, ProbeConfig, fan_geometry

    rng = np.random.default_rng(0)
    px = [fan_geometry(ProbeConfig(**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PROBE_RANGES.items()},
                                   height=240, width=320)).spacing[0] for _ in range(2000)]
    med = float(np.median(px))
    assert REFERENCE_FRAME_MM == pytest.approx((240 * med, 320 * med), rel=0.01)


def test_the_reference_comes_from_the_provenance(tiny_config):
    from dc2core.segmentation.model import ensemble_segmentation_models

    m = new_segmentation_model(tiny_config)
    assert reference_extent_mm(m) == REFERENCE_FRAME_MM  # a model that does not record it
    m.provenance["frame_extent_mm"] = [50.0, 70.0]
    assert reference_extent_mm(m) == (50.0, 70.0)
    assert reference_extent_mm(ensemble_segmentation_models([m, new_segmentation_model(tiny_config, seed=1)])) == \
        (50.0, 70.0)
    m.provenance["frame_extent_mm"] = ["x", None]  # unreadable: the default, not an error
    assert reference_extent_mm(m) == REFERENCE_FRAME_MM


def test_the_window_follows_the_gland_not_a_few_stray_pixels():
    t, s = 10, 32
    first = np.zeros((t, s, s), np.float32)
    first[:, 4:12, 10:20] = 0.9  # the gland, near the top
    first[0, 28:31, 1:3] = 0.8  # a few stray false positives deep down: a bounding box would follow them
    a, b = zoom_window(first, (48, 48), s)
    rows, cols = np.array([4, 12]) * 48 / s, np.array([10, 20]) * 48 / s  # the gland on the 48 x 48 grid
    assert a <= rows[0] and a + s >= rows[1] and b <= cols[0] and b + s >= cols[1]
    assert a == 0  # centred on the gland, clipped to the grid
    assert zoom_window(np.zeros((t, s, s), np.float32), (48, 48), s) is None


@pytest.mark.parametrize("texture", [False, True])
def test_a_coarse_sweep_gets_the_network_on_the_zoomed_window(tiny_config, texture):
    from dataclasses import replace

    cfg = replace(tiny_config, texture_mm=(1.0, 2.0)) if texture else tiny_config
    m = new_segmentation_model(cfg, seed=2)
    sweep = disc_sweep(4, t=6, h=64, w=80)  # 16 x 24 mm
    one = predict_frame_probabilities(m, sweep, temporal_sigma=0, zoom=False)
    assert one.zoom is None and one.small.shape == (6, 32, 32)
    m.provenance["frame_extent_mm"] = [10.0, 16.0]  # trained on frames of 10 x 16 mm: these are coarser
    two = predict_frame_probabilities(m, sweep, temporal_sigma=0)
    (zy, zx), grid = zoom_grid(sweep.shape, sweep.spacing, (10.0, 16.0), 32)
    assert two.zoom["grid"] == list(grid) == [51, 48] and two.zoom["factor"] == [round(zy, 3), round(zx, 3)]
    assert two.zoom["agreement"] is None or 0.0 <= two.zoom["agreement"] <= 1.0
    assert two.small.shape == (6, 51, 48)
    a, b = zoom_window(one.small, grid, 32)
    # inside the window: the network on the frames resized to the grid and cropped; 0 outside
    x = network_input(sweep.frames, cfg, sweep.field, grid=grid, window=(a, b))
    from dc2core.segmentation.frames import stack_input, texture_map
    from dc2core.segmentation.predict import _network

    tex = None
    if texture:
        tex = texture_map(sweep.frames, sweep.spacing, cfg, sweep.field, size=grid)[:, a:a + 32, b:b + 32]
    with _network(m, None) as forward:
        batch = stack_input(x, np.arange(6), cfg, tex)
        direct = 0.5 * (forward(batch) + forward(np.ascontiguousarray(batch[..., ::-1]))[..., ::-1])
    np.testing.assert_allclose(two.small[:, a:a + 32, b:b + 32], direct, atol=2e-5)
    outside = np.ones(grid, bool)
    outside[a:a + 32, b:b + 32] = False
    assert (two.small[:, outside] == 0).all()
    H, W = sweep.shape
    assert two.zoom["window_px"] == [round(a * H / grid[0]), round((a + 32) * H / grid[0]),
                                     round(b * W / grid[1]), round((b + 32) * W / grid[1])]
    # the full-frame probabilities stand for the frames as before
    full = predict_probabilities(m, sweep, temporal_sigma=0)
    assert full.shape == (6, H, W) and (full[:, ~sweep.field] == 0).all()
    np.testing.assert_allclose(full, np.asarray(two), atol=1e-6)
    # zoom=False is the first pass alone
    np.testing.assert_array_equal(predict_frame_probabilities(m, sweep, temporal_sigma=0, zoom=False).small,
                                  one.small)


def test_a_placeholder_spacing_is_not_zoomed(tiny_config):
    """A reader's placeholder spacing (PLUS's ElementSpacing 1 1) says nothing of the frame's extent."""
    m = new_segmentation_model(tiny_config, seed=2)
    m.provenance["frame_extent_mm"] = [10.0, 16.0]
    sweep = disc_sweep(4, t=6, h=64, w=80)
    assert predict_frame_probabilities(m, sweep).zoom is not None
    marked = sweep.with_(meta={**sweep.meta, "spacing_placeholder": True})
    one = predict_frame_probabilities(m, marked)
    assert one.zoom is None and one.small.shape == (6, 32, 32)
    np.testing.assert_array_equal(one.small, predict_frame_probabilities(m, sweep, zoom=False).small)


def test_a_sweep_at_the_training_scale_is_left_as_it_was(tiny_config):
    m = new_segmentation_model(tiny_config, seed=2)
    sweep = disc_sweep(4, t=6, h=64, w=80)
    m.provenance["frame_extent_mm"] = [16.0, 24.0]  # exactly these frames' extent
    a = predict_frame_probabilities(m, sweep)
    b = predict_frame_probabilities(m, sweep, zoom=False)
    assert a.zoom is None and a.small.shape == (6, 32, 32)
    np.testing.assert_array_equal(a.small, b.small)


def test_the_zoomed_probabilities_are_posed_and_reported(tiny_config, tmp_path):
    """segment_on_grid poses the (T, Gy, Gx) probabilities as it poses (T, S, S) ones, and says in
    its model summary (report.json) where it zoomed."""
    from dc2core.compounding import grid_for_sweep
    from dc2core.segmentation.model import save_segmentation_model
    from dc2core.segmentation.volume import segment_on_grid

    m = new_segmentation_model(tiny_config, seed=2)
    m.provenance["frame_extent_mm"] = [10.0, 16.0]
    path = save_segmentation_model(m, tmp_path / "m.safetensors", provenance=m.provenance)
    sweep = disc_sweep(4, t=6, h=64, w=80).with_(masks=None)
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    poses[:, 2, 3] = np.arange(6) * 0.5
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    seg = segment_on_grid(sweep, poses, grid, mode="predict", model=path)
    assert seg.model["zoom"]["grid"] == [51, 48] and seg.per_frame.small.shape == (6, 51, 48)
    assert seg.labelmap.shape == tuple(grid.size[::-1])
    plain = segment_on_grid(sweep, poses, grid, mode="predict", model=path, zoom=False)
    assert plain.model["zoom"] is None


def test_the_agreement_of_the_two_passes():
    from dc2core.segmentation.predict import pass_agreement

    first = np.zeros((4, 8, 8), np.float32)
    first[:, 2:6, 2:6] = 0.9
    same = np.zeros((4, 16, 16), np.float32)
    same[:, 4:12, 4:12] = 0.8  # the same gland on a grid twice as fine
    assert pass_agreement(first, same) == pytest.approx(1.0, abs=0.05)
    apart = np.zeros((4, 16, 16), np.float32)
    apart[:, 12:16, 0:3] = 0.8
    assert pass_agreement(first, apart) == 0.0
    half = np.zeros((4, 16, 16), np.float32)
    half[:, 4:12, 4:8] = 0.8  # half of it: Dice 2/3
    assert pass_agreement(first, half) == pytest.approx(2 / 3, abs=0.05)
    assert pass_agreement(np.zeros_like(first), np.zeros_like(same)) is None
