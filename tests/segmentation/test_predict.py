"""predict_probabilities: shapes, range, geometry, field; temporal smoothing and jitter."""
from __future__ import annotations

import numpy as np
import pytest

from seg_testlib import disc_sweep
from dc2core.segmentation import (area_jitter, new_segmentation_model, predict_probabilities, segment_sweep,
                                  smooth_along_sweep)
from dc2core.segmentation.frames import neighbour_windows, normalise_frames, resize_back, resize_frames


@pytest.mark.parametrize("t,h,w", [(1, 20, 30), (5, 40, 48), (7, 33, 17)])
def test_probabilities_shape_range_geometry(tiny_config, t, h, w):
    sweep = disc_sweep(0, t=t, h=h, w=w)
    p = predict_probabilities(new_segmentation_model(tiny_config), sweep, batch_size=3)
    assert p.shape == (t, h, w) and p.dtype == np.float32
    assert np.isfinite(p).all() and p.min() >= 0 and p.max() <= 1
    assert (p[:, ~sweep.field] == 0).all()


def test_no_field_means_no_zeroing(tiny_config):
    sweep = disc_sweep(0, t=4, field=False)
    p = predict_probabilities(new_segmentation_model(tiny_config), sweep, temporal_sigma=0)
    assert (p > 0).all()  # a sigmoid is never exactly 0


def test_batch_size_does_not_change_result(tiny_config):
    sweep = disc_sweep(1, t=9)
    m = new_segmentation_model(tiny_config)
    a = predict_probabilities(m, sweep, batch_size=1)
    b = predict_probabilities(m, sweep, batch_size=64)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_array_equal(segment_sweep(m, sweep, batch_size=64), b)


def test_progress_is_reported(tiny_config):
    import io

    from dc2core.progress import Progress

    buf = io.StringIO()
    predict_probabilities(new_segmentation_model(tiny_config), disc_sweep(0, t=5), batch_size=2,
                          progress=Progress("jsonl", stream=buf))
    assert '"stage": "segment"' in buf.getvalue() and '"done": 5' in buf.getvalue()


@pytest.mark.parametrize("kwargs", [dict(batch_size=0), dict(temporal_sigma=-1.0), dict(temporal_sigma=float("nan"))])
def test_bad_arguments_raise(tiny_config, kwargs):
    with pytest.raises(ValueError):
        predict_probabilities(new_segmentation_model(tiny_config), disc_sweep(0, t=3), **kwargs)


def test_neighbour_windows_replicate_ends():
    x = np.arange(4, dtype=np.float32)[:, None, None] * np.ones((4, 2, 2), np.float32)
    w = neighbour_windows(x, np.array([0, 2, 3]), 1)
    assert w.shape == (3, 3, 2, 2)
    np.testing.assert_array_equal(w[:, :, 0, 0], [[0, 0, 1], [1, 2, 3], [2, 3, 3]])
    np.testing.assert_array_equal(neighbour_windows(x, np.array([1]), 0)[:, :, 0, 0], [[1]])


def test_neighbour_windows_with_a_step():
    x = np.arange(10, dtype=np.float32)[:, None, None] * np.ones((10, 2, 2), np.float32)
    w = neighbour_windows(x, np.array([0, 5, 9]), 2, 3)  # t-6, t-3, t, t+3, t+6, ends clamped
    np.testing.assert_array_equal(w[:, :, 1, 1], [[0, 0, 0, 3, 6], [0, 2, 5, 8, 9], [3, 6, 9, 9, 9]])


def test_context_step_config():
    from dc2core.segmentation import SegConfig

    cfg = SegConfig(context=2, context_step=3)
    assert cfg.in_channels == 5 and cfg.to_dict()["context_step"] == 3
    assert SegConfig.from_dict(cfg.to_dict()) == cfg
    assert "context_step" not in SegConfig().to_dict()  # older models' headers are written as before
    assert SegConfig.from_dict(SegConfig().to_dict()).context_step == 1
    with pytest.raises(ValueError, match="context_step"):
        SegConfig(context_step=0)


def test_normalisation_known_answer(tiny_config):
    frames = np.zeros((2, 10, 10), np.uint8)
    frames[:, :, 5:] = 100  # percentile 99 inside the field = 100
    field = np.zeros((10, 10), bool)
    field[:, 5:] = True
    n = normalise_frames(frames, tiny_config, field)
    np.testing.assert_allclose(n[:, :, 5:], 1.0)
    assert (normalise_frames(np.zeros((2, 4, 4), np.uint8), tiny_config) == 0).all()


def test_resize_round_trip_keeps_a_large_shape():
    m = np.zeros((1, 60, 80), np.float32)
    m[0, 15:45, 20:60] = 1
    back = resize_back(resize_frames(m, 32), (60, 80))
    assert back.shape == (1, 60, 80)
    assert np.abs((back >= 0.5).astype(np.float32) - m).mean() < 0.02


def test_area_jitter_known_answers():
    steady = np.zeros((5, 10, 10), np.uint8)
    steady[:, 2:6, 2:6] = 1
    assert area_jitter(steady) == 0.0
    flick = steady.copy()
    flick[1::2] = 0
    flick[1::2, 2:4, 2:6] = 1  # areas 16, 8, 16, 8, 16: |diff| = 8, mean area 12.8
    assert area_jitter(flick) == pytest.approx(8 / 12.8)
    assert area_jitter(steady, reference=steady) == 0.0
    assert area_jitter(np.zeros((3, 4, 4))) == 0.0
    # a steadily growing truth has jitter, a prediction that tracks it with a constant error has none
    grow = np.zeros((4, 10, 10), np.uint8)
    for t in range(4):
        grow[t, :t + 2, :] = 1
    shrunk = grow.copy()
    shrunk[:, 0, :3] = 0  # always 3 pixels short
    assert area_jitter(grow) > 0 and area_jitter(shrunk, reference=grow) == pytest.approx(0.0)


def test_temporal_smoothing_reduces_jitter():
    """Flickering probabilities (independent noise per frame) become steady after smoothing."""
    rng = np.random.default_rng(0)
    t, h, w = 40, 32, 32
    yy, xx = np.mgrid[0:h, 0:w]
    disc = ((yy - 16) ** 2 + (xx - 16) ** 2 <= 8 ** 2).astype(np.float32)
    true = np.repeat(disc[None], t, axis=0)
    # per-frame global offset of the probabilities: the boundary moves in and out
    blur = np.exp(-((np.sqrt((yy - 16) ** 2 + (xx - 16) ** 2) - 8) / 2.0).clip(-20, 20))
    soft = 1 / (1 + blur)
    probs = np.clip(soft[None] + rng.normal(0, 0.15, size=(t, 1, 1)), 0, 1).astype(np.float32)
    raw = area_jitter(probs >= 0.5, reference=true)
    smooth = area_jitter(smooth_along_sweep(probs, 2.0) >= 0.5, reference=true)
    assert raw > 0.05 and smooth < 0.5 * raw
    assert smooth_along_sweep(probs, 0) is probs
    assert smooth_along_sweep(probs, 2.0).shape == probs.shape


def mirrored(sweep):
    return sweep.with_(frames=np.ascontiguousarray(sweep.frames[..., ::-1]),
                       field=None if sweep.field is None else np.ascontiguousarray(sweep.field[:, ::-1]))


@pytest.mark.parametrize("texture", [False, True])
def test_mirror_average_is_the_mean_of_the_two_looks(tiny_config, texture):
    from dataclasses import replace

    from dc2core.segmentation.predict import predict_frame_probabilities

    cfg = replace(tiny_config, texture_mm=(1.0, 2.0), context_step=2) if texture else tiny_config
    m, sweep = new_segmentation_model(cfg, seed=3), disc_sweep(2, t=6, h=40, w=52)
    once = predict_frame_probabilities(m, sweep, temporal_sigma=0, mirror=False).small
    other = predict_frame_probabilities(m, mirrored(sweep), temporal_sigma=0, mirror=False).small[..., ::-1]
    both = predict_frame_probabilities(m, sweep, temporal_sigma=0).small  # the default
    assert np.abs(once - other).max() > 1e-3  # an untrained network is not mirror-symmetric ...
    np.testing.assert_allclose(both, 0.5 * (once + other), atol=2e-5)  # ... the average of both looks is
    # and so does not depend on which way round the probe was held
    flipped = predict_frame_probabilities(m, mirrored(sweep), temporal_sigma=0).small[..., ::-1]
    np.testing.assert_allclose(flipped, both, atol=2e-5)
    # predict_probabilities passes the choice on
    full = predict_frame_probabilities(m, sweep, temporal_sigma=0, mirror=False)
    np.testing.assert_allclose(predict_probabilities(m, sweep, temporal_sigma=0, mirror=False), np.asarray(full),
                               atol=1e-6)
    assert np.abs(predict_probabilities(m, sweep, temporal_sigma=0) - np.asarray(full)).max() > 1e-4
