"""segment_on_grid / start_segmentation: the network in a background thread gives the labelmap
of the foreground run; its errors reach the caller; the spare-core rule."""
from __future__ import annotations

import numpy as np
import pytest

from seg_testlib import disc_sweep
from dc2core.compounding import grid_for_sweep
from dc2core.segmentation import load_segmentation_model
from dc2core.segmentation import volume as vol
from dc2core.segmentation.predict import FrameProbabilities


def posed(t=14):
    sweep = disc_sweep(3, t=t, h=48, w=64)
    poses = np.repeat(np.eye(4)[None], t, axis=0)
    poses[:, 2, 3] = np.arange(t) * 0.4  # frames 0.4 mm apart along z
    return sweep.with_(masks=None, poses=poses), poses


def test_background_network_gives_the_foreground_labelmap():
    sweep, poses = posed()
    grid = grid_for_sweep(sweep, poses, spacing=0.3)
    fg = vol.start_segmentation(sweep, background=False).on_grid(poses, grid)
    pending = vol.start_segmentation(sweep, background=True)
    bg = pending.on_grid(poses, grid)
    assert fg.source == bg.source == "predicted" and isinstance(bg.per_frame, FrameProbabilities)
    # one torch thread in the background, two in the foreground: the same up to float rounding
    np.testing.assert_allclose(fg.per_frame.small, bg.per_frame.small, atol=1e-5)
    assert (fg.labelmap != bg.labelmap).sum() <= fg.labelmap.sum() // 10000
    assert pending.network_seconds > 0
    full = np.asarray(bg.per_frame)  # stands in for the (T, H, W) probabilities
    assert full.shape == bg.per_frame.shape == sweep.frames.shape and full.dtype == np.float32
    assert (full[:, ~sweep.field] == 0).all() and 0 <= full.min() and full.max() <= 1
    assert np.array_equal(vol.segment_on_grid(sweep, poses, grid).labelmap, fg.labelmap)


def test_an_error_of_the_background_network_reaches_on_grid():
    sweep, poses = posed(6)
    grid = grid_for_sweep(sweep, poses, spacing=0.5)
    model = load_segmentation_model(None)
    model.net.to("meta")  # a real failure: nothing can be copied out of a meta tensor
    pending = vol.PendingSegmentation(sweep, "predicted")
    pending.start(model, background=True)
    with pytest.raises((RuntimeError, NotImplementedError)):
        pending.on_grid(poses, grid)


@pytest.mark.parametrize("cpus,load,spare", [(2, 0.3, True), (2, 1.5, False), (1, 0.0, False), (16, 9.0, True)])
def test_spare_core_rule(monkeypatch, cpus, load, spare):
    import os

    monkeypatch.setattr(os, "cpu_count", lambda: cpus)
    monkeypatch.setattr(os, "getloadavg", lambda: (load, load, load))
    assert vol.spare_core() is spare
