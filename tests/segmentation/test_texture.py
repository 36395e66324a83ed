"""The texture channel: a native-resolution map of how much the echo varies at the tissue's scale."""
from __future__ import annotations

import json

import numpy as np
import pytest

from seg_testlib import disc_sweep
from dc2core.runtime import setup_torch
from dc2core.segmentation import SegConfig, SegTrainConfig, load_segmentation_model
from dc2core.segmentation.augment import AugmentConfig, apply_augment, sample_augment
from dc2core.segmentation.frames import stack_input, texture_map
from dc2core.segmentation.predict import predict_frame_probabilities
from dc2core.segmentation.train import train_on_sweeps

torch = setup_torch()
CFG = SegConfig(size=32, context=1, channels=(4, 8, 16), strides=(2, 2), texture_mm=(1.0, 2.0))


def _two_textures(h=120, w=160, spacing=0.25, t=3, seed=0, db_per_level=0.5, offset=120.0):
    """B-mode frames (gray level linear in dB, as scanners and the simulator display them) of
    speckle over a steady left half and a heterogeneous right half (a smooth log-echo field of
    sd 5 dB at a 3 mm scale): gray = offset + dB / db_per_level, floats, the field the whole frame."""
    rng = np.random.default_rng(seed)
    from scipy.ndimage import gaussian_filter

    het = gaussian_filter(rng.standard_normal((h, w)), 3.0 / spacing)
    het *= 5.0 / het[:, w // 2:].std()
    het[:, : w // 2] = 0.0
    # speckle: the envelope of a complex Gaussian field through a 0.3 mm PSF (band-limited, so
    # that point-sampling it more coarsely keeps its spread, as scan conversion does)
    iq = rng.standard_normal((t, h, w)) + 1j * rng.standard_normal((t, h, w))
    iq = np.stack([gaussian_filter(x.real, 0.3 / spacing) + 1j * gaussian_filter(x.imag, 0.3 / spacing) for x in iq])
    env = np.abs(iq)
    return offset + (20 * np.log10(env / env.mean() + 1e-6) + het[None]) / db_per_level


def test_texture_is_higher_where_the_tissue_varies_and_ignores_the_dynamic_range():
    frames = _two_textures()
    full = np.ones(frames.shape[1:], bool)
    tex = texture_map(frames, (0.25, 0.25), CFG, full)
    assert tex.shape == (3, 32, 32) and tex.dtype == np.float32
    left, right = tex[:, 6:26, 3:13].mean(), tex[:, 6:26, 19:29].mean()
    assert right > 1.3 * left, (left, right)
    # another displayed dynamic range (a scale of the gray levels): nearly the same map
    other = texture_map(1.6 * frames, (0.25, 0.25), CFG, full)
    np.testing.assert_allclose(other, tex, atol=0.03)


def test_a_blank_sweep_has_no_texture():
    assert texture_map(np.full((2, 40, 40), 7.0), (0.3, 0.3), CFG, np.ones((40, 40), bool)).max() < 0.02  # float32 rounding only


def test_texture_windows_are_in_mm_not_pixels():
    """The same tissue sampled at 0.2 and 0.4 mm gives nearly the same map (windows in mm)."""
    fine = _two_textures(h=240, w=320, spacing=0.2)
    coarse = fine[:, ::2, ::2]
    a = texture_map(coarse, (0.4, 0.4), CFG, np.ones(coarse.shape[1:], bool))
    b = texture_map(fine, (0.2, 0.2), CFG, np.ones(fine.shape[1:], bool))
    inner = (slice(None), slice(4, 28), slice(4, 28))
    assert np.corrcoef(a[inner].ravel(), b[inner].ravel())[0, 1] > 0.9
    assert abs(a[inner].mean() - b[inner].mean()) < 0.25 * a[inner].mean()


def test_outside_the_field_is_zero_and_the_fan_edge_is_not_texture():
    frames = _two_textures()
    frames[:, :, :30] = 0  # outside the fan
    field = np.ones(frames.shape[1:], bool)
    field[:, :30] = False
    tex = texture_map(frames, (0.25, 0.25), CFG, field)
    assert np.all(tex[:, :, :5] == 0)
    # next to the edge, inside, the steady half stays steady (a normalised convolution)
    assert tex[:, 6:26, 8:12].mean() < 1.5 * tex[:, 6:26, 11:15].mean() + 0.05
    # without a field the fan is detected
    auto = texture_map(np.clip(frames, 0, 255).astype(np.uint8), (0.25, 0.25), CFG)
    assert np.all(auto[:, :, :5] == 0)


def test_config_round_trip_and_old_headers():
    assert CFG.in_channels == 4 and SegConfig().in_channels == 3
    d = CFG.to_dict()
    assert d["texture_mm"] == [1.0, 2.0] and SegConfig.from_dict(json.loads(json.dumps(d))) == CFG
    assert "texture_mm" not in SegConfig().to_dict()  # an old model's header is written as before
    assert SegConfig.from_dict(SegConfig().to_dict()).texture_mm is None
    for bad in ((1.0,), (0.0, 2.0), (1.0, float("nan"))):
        with pytest.raises(ValueError, match="texture_mm"):
            SegConfig(texture_mm=bad)
    with pytest.raises(ValueError, match="no texture channel"):
        texture_map(np.zeros((1, 8, 8)), (1, 1), SegConfig())


def test_stack_input_appends_the_frames_own_texture():
    x = np.arange(4, dtype=np.float32)[:, None, None] * np.ones((4, 32, 32), np.float32)
    tex = 10 + x
    out = stack_input(x, np.array([0, 3]), CFG, tex)
    assert out.shape == (2, 4, 32, 32)
    np.testing.assert_array_equal(out[:, :, 0, 0], [[0, 0, 1, 10], [2, 3, 3, 13]])
    with pytest.raises(ValueError, match="texture"):
        stack_input(x, np.array([0]), CFG, None)
    assert stack_input(x, np.array([1]), SegConfig(size=32, channels=(4, 8, 16), strides=(2, 2))).shape == (1, 3, 32, 32)


def test_augmentation_moves_the_texture_but_leaves_its_values_to_gamma():
    gen = torch.Generator().manual_seed(3)
    params = sample_augment(AugmentConfig(texture_contrast=False), 8, gen, texture=True)
    params["flip"][:] = True
    x = torch.rand(8, 4, 32, 32)
    y = torch.zeros(8, 1, 32, 32)
    y[:, :, 10:20, 8:14] = 1
    xa, ya = apply_augment(x.clone(), y.clone(), params, clip=2.0, texture=True)
    # what the texture channel gets: the same geometry as the mask, values times the gamma only
    want, _ = apply_augment(x[:, 3:4].clone().expand(8, 3, 32, 32).contiguous(), y.clone(),
                            {**params, "gain": torch.ones(8), "ramp": torch.zeros(8), "noise": torch.zeros(8),
                             "contrast": torch.ones(8), "gamma": torch.ones(8)}, clip=2.0)
    g = params["gamma"][:, None, None]
    np.testing.assert_allclose(xa[:, 3].numpy(), (want[:, 0] * g).clamp(0, 2).numpy(), atol=1e-5)
    # the intensity channels get what they got before
    xi, _ = apply_augment(x[:, :3].clone(), y.clone(), params, clip=2.0)
    np.testing.assert_allclose(xa[:, :3].numpy(), xi.numpy(), atol=1e-6)


def test_a_texture_model_trains_saves_and_segments(tmp_path, monkeypatch):
    train = [(f"p{i}", disc_sweep(i, t=8)) for i in range(2)]
    val = [("v0", disc_sweep(10, t=8))]
    res = train_on_sweeps(train, val, [], tmp_path / "run", config=CFG,
                          train=SegTrainConfig(epochs=1, batch_size=4, seed=0))
    model = load_segmentation_model(res.best_path)
    assert model.config.texture_mm == (1.0, 2.0) and model.config.in_channels == 4
    sweep = disc_sweep(11, t=8)
    probs = predict_frame_probabilities(model, sweep)
    assert probs.small.shape == (8, 32, 32) and np.isfinite(probs.small).all()
    pytest.importorskip("onnxruntime")
    from dc2core.onnx_inference import export_model

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    export_model(res.best_path)
    ort = load_segmentation_model(res.best_path, backend="auto")
    assert ort.backend == "onnxruntime"
    np.testing.assert_allclose(predict_frame_probabilities(ort, sweep).small, probs.small, atol=1e-5)


def test_texture_contrast_scales_the_texture_inside_the_gland_only():
    cfg = AugmentConfig(flip_lr=0, p_affine=0, gain_sd=0, ramp=0, gamma=0, noise=0, gland_contrast=False,
                        p_texture_contrast=1.0, texture_factor=(0.5, 0.5))
    params = sample_augment(cfg, 2, torch.Generator().manual_seed(0), texture=True)
    assert torch.all(params["texture_contrast"] == 0.5)
    x = torch.full((2, 4, 48, 48), 0.8)
    y = torch.zeros(2, 1, 48, 48)
    y[:, :, 14:34, 14:34] = 1
    xa, _ = apply_augment(x.clone(), y, params, clip=2.0, texture=True)
    assert xa[:, 3, 24, 24].allclose(torch.tensor(0.4), atol=1e-3)   # deep inside: halved
    assert xa[:, 3, 2, 2].allclose(torch.tensor(0.8), atol=1e-3)     # far outside: as it was
    np.testing.assert_allclose(xa[:, :3].numpy(), 0.8, atol=1e-5)    # the frames: untouched
    # a model without a texture channel draws nothing for it: the same stream as before
    a = sample_augment(AugmentConfig(), 4, torch.Generator().manual_seed(1))
    b = sample_augment(AugmentConfig(texture_contrast=False), 4, torch.Generator().manual_seed(1), texture=True)
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
    assert torch.all(a["texture_contrast"] == 1)
