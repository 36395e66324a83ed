"""Training: the loss falls on a trivial task, runs replay exactly, metrics and augmentation."""
from __future__ import annotations

import json

import numpy as np
import pytest

from seg_testlib import disc_sweep
from dc2core.errors import OutputExistsError, SweepError
from dc2core.runtime import setup_torch
from dc2core.segmentation import (SegConfig, SegTrainConfig, load_segmentation_model, new_segmentation_model,
                                  save_segmentation_model)
from dc2core.segmentation.augment import AugmentConfig, apply_augment, sample_augment
from dc2core.segmentation.metrics import dice_counts, frame_dice, summarise
from dc2core.errors import DC2Error
from dc2core.segmentation.train import add_provenance, evaluate, read_manifest, train_on_sweeps

torch = setup_torch()


def _sets(t=12):
    train = [(f"p{i}", disc_sweep(i, t=t)) for i in range(3)]
    val = [("v0", disc_sweep(10, t=t))]
    test = [("t0", disc_sweep(11, t=t))]
    return train, val, test


def test_a_few_steps_reduce_the_loss(tmp_path, tiny_config):
    train, val, test = _sets()
    res = train_on_sweeps(train, val, test, tmp_path / "run", config=tiny_config,
                          train=SegTrainConfig(epochs=4, batch_size=6, lr=3e-2, seed=0))
    losses = [h["train_loss"] for h in res.history]
    assert losses[-1] < losses[0] * 0.9
    assert max(h["val_patient_dice"] for h in res.history) > 0.6  # the bright disc is learnt
    assert res.best_path.is_file() and res.last_path.is_file()
    summary = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert summary["best_epoch"] == res.best_epoch and len(summary["history"]) == 4
    assert 0 <= res.test["patient_dice"] <= 1 and "no_smoothing_frame_dice" in res.test
    best = load_segmentation_model(res.best_path)
    assert best.provenance["epoch"] == res.best_epoch
    assert best.provenance["val"]["patient_dice"] == pytest.approx(max(h["val_patient_dice"] for h in res.history))
    # the scale the gland was learnt at (40 x 48 frames of 0.3 x 0.25 mm), the zoomed pass's reference
    assert best.provenance["frame_extent_mm"] == [10.0, 14.4]


def test_training_is_reproducible(tmp_path, tiny_config):
    train, val, _ = _sets(t=8)
    tc = SegTrainConfig(epochs=1, batch_size=4, seed=5)
    a = train_on_sweeps(train, val, [], tmp_path / "a", config=tiny_config, train=tc)
    b = train_on_sweeps(train, val, [], tmp_path / "b", config=tiny_config, train=tc)
    sa = load_segmentation_model(a.last_path).net.state_dict()
    sb = load_segmentation_model(b.last_path).net.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a.history[0]["train_loss"] == b.history[0]["train_loss"]


def test_without_val_the_last_epoch_is_kept(tmp_path, tiny_config):
    train, _, _ = _sets(t=6)
    res = train_on_sweeps(train, [], [], tmp_path / "r", config=tiny_config,
                          train=SegTrainConfig(epochs=2, batch_size=4, samples_per_epoch=8))
    assert res.best_epoch == 2 and res.val is None and res.test is None


def test_refuses_existing_output_and_unmasked_sweeps(tmp_path, tiny_config):
    train, _, _ = _sets(t=4)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "x").write_text("keep")
    with pytest.raises(OutputExistsError):
        train_on_sweeps(train, [], [], tmp_path / "run", config=tiny_config)
    with pytest.raises(SweepError, match="no masks"):
        train_on_sweeps([("p", disc_sweep(0, t=4).with_(masks=None))], [], [], tmp_path / "new", config=tiny_config)


def test_one_public_name_per_config():
    import dc2core.segmentation as seg

    assert seg.SegTrainConfig is SegTrainConfig and seg.SegTrainResult.__module__ == "dc2core.segmentation.train"
    for old in ("TrainConfig", "TrainResult"):  # the motion network's names, in dc2core.config / dc2core.training
        assert not hasattr(seg, old)


@pytest.mark.parametrize("kwargs", [dict(epochs=0), dict(batch_size=0), dict(lr=0.0), dict(samples_per_epoch=0),
                                    dict(max_minutes=0)])
def test_bad_train_config(kwargs):
    with pytest.raises(ValueError):
        SegTrainConfig(**kwargs)


def test_manifest_validation(tmp_path):
    with pytest.raises(DC2Error, match="manifest.csv"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("case,patient,path\nc,p,x\n")
    with pytest.raises(DC2Error, match="lacks columns"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,mask_path\nc,p,holdout,x.mha,m.mha\n")
    with pytest.raises(DC2Error, match="split"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,mask_path\nc,p,train,x.mha,/abs/m.mha\n")
    rows = read_manifest(tmp_path)
    assert rows[0]["path"] == str(tmp_path / "x.mha") and rows[0]["mask_path"] == "/abs/m.mha"
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,mask_path\nc,p,train,x.mha,\n")
    with pytest.raises(SweepError, match="no mask_path"):
        read_manifest(tmp_path)


def test_dice_known_answers():
    a = np.zeros((3, 4, 4), bool)
    b = np.zeros((3, 4, 4), bool)
    a[0, :2] = True
    b[0, :2] = True          # frame 0: identical -> 1
    a[1, :2] = True
    b[1, :1] = True          # frame 1: 8 vs 4, overlap 4 -> 2*4/12
    d = frame_dice(a, b)     # frame 2: both empty -> NaN
    assert d[0] == 1.0 and d[1] == pytest.approx(8 / 12) and np.isnan(d[2])
    assert dice_counts(a, b) == (12, 28)
    s = summarise({"p": {"frame": [1.0, 0.5], "inter": [3], "total": [8]},
                   "q": {"frame": [0.0], "inter": [0], "total": [0]}})
    assert s["patient_dice"] == pytest.approx((0.75 + 1.0) / 2)
    assert s["patient_frame_dice"] == pytest.approx(0.375) and s["frame_dice"] == pytest.approx(0.5)


def test_evaluate_a_perfect_model(tiny_config, monkeypatch):
    """evaluate() pools Dice per patient; with predictions equal to the truth all scores are 1."""
    import dc2core.segmentation.train as train_mod

    sweeps = [disc_sweep(0, t=6), disc_sweep(1, t=6), disc_sweep(2, t=6)]
    lookup = {id(s): s.masks.astype(np.float32) for s in sweeps}
    monkeypatch.setattr(train_mod, "predict_probabilities", lambda m, s, **k: lookup[id(s)])
    out = evaluate(None, sweeps, ["a", "a", "b"])
    assert out["patient_dice"] == 1.0 and out["frame_dice"] == 1.0 and out["n_patients"] == 2
    assert out["jitter_excess"] == 0.0 and out["jitter_pred"] == out["jitter_true"]


#: only the label-conditioned parts (everything global switched off)
LABEL_ONLY = dict(flip_lr=0.0, p_affine=0.0, gain_sd=0.0, ramp=0.0, gamma=0.0, noise=0.0)


def test_augmentation_flips_only_laterally_and_replays():
    cfg = AugmentConfig(flip_lr=1.0, p_affine=0.0, gain_sd=0.0, ramp=0.0, gamma=0.0, noise=0.0,
                        gland_contrast=False, rim_attenuation=False)
    x = torch.zeros(2, 3, 8, 8)
    x[:, :, 1, 0] = 1.0           # near the probe face, left column
    y = (x[:, :1] > 0).float()
    p = sample_augment(cfg, 2, torch.Generator().manual_seed(0))
    xa, ya = apply_augment(x, y, p, clip=2.0)
    assert (xa[:, :, 1, 7] == 1).all() and xa.sum() == x.sum()   # lateral mirror, same depth row
    assert torch.equal(ya[:, 0] > 0, xa[:, 0] > 0)
    full = AugmentConfig()
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    xr = torch.rand(4, 3, 16, 16)
    yr = (torch.rand(4, 1, 16, 16) > 0.5).float()
    a1 = apply_augment(xr, yr, sample_augment(full, 4, g1), clip=2.0)
    a2 = apply_augment(xr, yr, sample_augment(full, 4, g2), clip=2.0)
    assert torch.equal(a1[0], a2[0]) and torch.equal(a1[1], a2[1])
    assert a1[0].min() >= 0 and a1[0].max() <= 2.0 and set(a1[1].unique().tolist()) <= {0.0, 1.0}


def test_augmentation_moves_mask_with_image():
    cfg = AugmentConfig(flip_lr=0.0, p_affine=1.0, zoom=0.0, shift=0.25, gain_sd=0.0, ramp=0.0, gamma=0.0, noise=0.0)
    x = torch.zeros(1, 1, 32, 32)
    x[:, :, 12:20, 12:20] = 1.0
    y = x.clone()
    xa, ya = apply_augment(x, y, sample_augment(cfg, 1, torch.Generator().manual_seed(1)), clip=2.0)
    com = lambda a: (a[0, 0].nonzero().float().mean(0))  # noqa: E731
    assert torch.allclose(com(xa > 0.5), com(ya > 0.5), atol=0.5)


def _gland_scene(b=4, c=3, s=64, radius=14.0, rim=0.0, seed=0):
    """x (b, c, s, s): speckle-like background 0.3-0.5, a disc 'gland' at 0.7, and ``rim`` added
    to the pixels 1-2 px outside it (a capsule line); y the disc; d the outside distance (px)."""
    g = torch.Generator().manual_seed(seed)
    ii, jj = torch.meshgrid(torch.arange(s, dtype=torch.float32), torch.arange(s, dtype=torch.float32), indexing="ij")
    r = torch.hypot(ii - s / 2, jj - s / 2)
    y = (r <= radius).float()[None, None].repeat(b, 1, 1, 1)
    x = 0.3 + 0.2 * torch.rand(b, c, s, s, generator=g)
    x = torch.where(y > 0, 0.7 + 0.1 * torch.rand(b, c, s, s, generator=g), x)
    from scipy.ndimage import distance_transform_edt

    d = torch.from_numpy(distance_transform_edt(y[0, 0].numpy() == 0)).float()
    x = x + rim * ((d >= 1) & (d <= 2)).float()
    return x, y, d


def test_label_augmentation_replays_and_off_draws_nothing():
    x, y, _ = _gland_scene()
    full = AugmentConfig(gland_contrast=True, rim_attenuation=True)
    p1 = sample_augment(full, 4, torch.Generator().manual_seed(5))
    p2 = sample_augment(full, 4, torch.Generator().manual_seed(5))
    a1, a2 = apply_augment(x, y, p1, clip=2.0), apply_augment(x, y, p2, clip=2.0)
    assert torch.equal(a1[0], a2[0]) and torch.equal(a1[1], a2[1])
    off = AugmentConfig(gland_contrast=False, rim_attenuation=False)
    g_on, g_off = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    p_on, p_off = sample_augment(full, 4, g_on), sample_augment(off, 4, g_off)
    for k in ("flip", "zoom", "shift", "gain", "ramp", "gamma", "noise", "seed"):  # drawn first, unchanged
        assert torch.equal(torch.as_tensor(p_on[k]), torch.as_tensor(p_off[k])), k
    assert (p_off["contrast"] == 1).all() and (p_off["rim"] == 0).all()
    # off draws nothing more: the next draw is the one after the global parameters
    ref = torch.Generator().manual_seed(5)
    sample_augment(AugmentConfig(gland_contrast=False, rim_attenuation=False, noise=0.3), 4, ref)
    assert torch.equal(torch.rand(3, generator=g_off), torch.rand(3, generator=ref))
    assert not torch.equal(torch.rand(3, generator=g_on), torch.rand(3, generator=torch.Generator().manual_seed(5)))
    # all off (global too): the frames come back as they were
    none = AugmentConfig(**LABEL_ONLY, gland_contrast=False, rim_attenuation=False)
    xa, ya = apply_augment(x, y, sample_augment(none, 4, torch.Generator().manual_seed(0)), clip=2.0)
    assert torch.equal(xa, x) and torch.equal(ya, y)
    with pytest.raises(ValueError, match="contrast"):
        AugmentConfig(contrast=(0.0, 1.5))


def test_gland_contrast_scales_the_gland_by_the_drawn_factor():
    cfg = AugmentConfig(**LABEL_ONLY, p_contrast=1.0, rim_attenuation=False)
    many = sample_augment(cfg, 2000, torch.Generator().manual_seed(1))["contrast"]
    assert 0.5 <= many.min() < 0.55 and 1.55 < many.max() <= 1.6      # darker and brighter
    assert abs(float(torch.log(many).mean()) - (np.log(0.5) + np.log(1.6)) / 2) < 0.03   # log-uniform
    half = sample_augment(AugmentConfig(p_contrast=0.5), 2000, torch.Generator().manual_seed(1))["contrast"]
    assert 0.45 < float((half != 1).float().mean()) < 0.55
    x, y, d = _gland_scene(b=3)
    p = sample_augment(cfg, 3, torch.Generator().manual_seed(2))
    p["contrast"] = torch.tensor([0.5, 1.0, 1.6])
    xa, ya = apply_augment(x, y, p, clip=2.0)
    assert torch.equal(ya, y)                                          # the mask is not touched
    from scipy.ndimage import distance_transform_edt

    inner = torch.from_numpy(distance_transform_edt(y[0, 0].numpy() > 0)).float() >= 6
    outer = d >= 6
    for i, f in enumerate((0.5, 1.0, 1.6)):
        for ch in range(3):                                            # every neighbour channel alike
            ratio = xa[i, ch][inner].mean() / x[i, ch][inner].mean()
            assert abs(float(ratio) - f) < 1e-3
            assert torch.allclose(xa[i, ch][outer], x[i, ch][outer], atol=1e-4)   # surroundings kept
    edge = (d >= 1) & (d <= 2)                                         # a soft edge, not a step
    assert 0.5 < float((xa[0, 0][edge] / x[0, 0][edge]).mean()) < 0.99


def test_rim_attenuation_lowers_the_capsule_line_to_the_background():
    cfg = AugmentConfig(**LABEL_ONLY, gland_contrast=False, rim_attenuation=True, p_rim=1.0)
    x, y, d = _gland_scene(b=3, rim=0.8)
    p = sample_augment(cfg, 3, torch.Generator().manual_seed(3))
    p["rim"] = torch.tensor([0.0, 0.5, 1.0])
    xa, ya = apply_augment(x, y, p, clip=2.0)
    assert torch.equal(ya, y) and torch.equal(xa[0], x[0])             # strength 0: unchanged
    ring, bg = (d >= 1) & (d <= 2), (d >= 5) & (d <= 9)
    before = float(x[2, 1][ring].mean())                               # 0.4 + 0.8
    back = float(x[2, 1][bg].mean())                                   # about 0.4
    half, full = float(xa[1, 1][ring].mean()), float(xa[2, 1][ring].mean())
    assert abs(full - back) < 0.05 * back                              # strength 1: the background's level
    assert abs(half - (before + back) / 2) < 0.1 * before              # strength 0.5: half way
    for ch in range(3):                                                # the same in every channel
        assert float(xa[2, ch][ring].mean()) < 0.5 * float(x[2, ch][ring].mean())
    keep = (d == 0) | (d > 3)                                          # gland and background untouched
    assert torch.allclose(xa[1:, :, keep], x[1:, :, keep])
    tex = xa[2, 1][ring] / x[2, 1][ring]                               # the rim's own speckle is kept
    assert float(tex.std() / tex.mean()) < 0.1
    # an empty mask (a frame beyond the gland): nothing changes
    xe, ye = apply_augment(x, torch.zeros_like(y), p, clip=2.0)
    assert torch.equal(xe, x) and not ye.any()


def test_blur_widens_the_speckle_laterally_and_is_off_by_default():
    cfg = AugmentConfig(**LABEL_ONLY, gland_contrast=False, p_blur=1.0, blur_px=(2.0, 2.0))
    p = sample_augment(cfg, 200, torch.Generator().manual_seed(4))
    assert (p["blur"][:, 0] == 2.0).all() and (p["blur"][:, 1] >= 0).all() and (p["blur"][:, 1] <= 2.0).all()
    assert 0.4 < float(p["blur"][:, 1].mean()) / 2.0 < 0.6            # axial: a uniform fraction of the lateral
    g = torch.Generator().manual_seed(0)
    x = 0.5 + 0.2 * torch.randn(2, 3, 48, 48, generator=g)             # white speckle
    y = torch.zeros(2, 1, 48, 48)
    p = sample_augment(cfg, 2, torch.Generator().manual_seed(1))
    p["blur"] = torch.tensor([[2.0, 0.0], [0.0, 0.0]])                 # lateral only; the second sample untouched
    xa, _ = apply_augment(x, y, p, clip=2.0)
    assert torch.equal(xa[1], x[1].clamp(0, 2.0))

    def lag1(a, dim):
        a = a[:, 8:-8, 8:-8] - a[:, 8:-8, 8:-8].mean()
        return float((a * a.roll(1, dim)).mean() / (a * a).mean())

    assert lag1(xa[0], 2) > 0.8 and abs(lag1(xa[0], 1)) < 0.1          # correlated along W (lateral) only
    assert abs(float(xa[0, :, 8:-8, 8:-8].mean()) - 0.5) < 0.02        # the level is kept
    for ch in range(3):                                                # every neighbour channel alike
        assert torch.allclose(xa[0, ch], from_blur(x[0, ch]), atol=1e-5)
    # off (the default): nothing drawn, the parameters as before
    g_off, g_ref = torch.Generator().manual_seed(6), torch.Generator().manual_seed(6)
    sample_augment(AugmentConfig(), 4, g_off)
    q = sample_augment(AugmentConfig(p_blur=0.5), 4, g_ref)
    assert not torch.equal(torch.rand(2, generator=g_off), torch.rand(2, generator=g_ref))  # on: it draws
    base = sample_augment(AugmentConfig(), 4, torch.Generator().manual_seed(6))
    for k in ("flip", "zoom", "gain", "contrast"):
        assert torch.equal(base[k], q[k]), k                           # drawn before the blur, unchanged
    assert (base["blur"] == 0).all()
    with pytest.raises(ValueError, match="p_blur"):
        AugmentConfig(p_blur=1.5)
    with pytest.raises(ValueError, match="blur_px"):
        AugmentConfig(blur_px=(2.0, 1.0))


def from_blur(a):
    from dc2core.segmentation.augment import gaussian_blur

    return gaussian_blur(a, 0.0, 2.0)


def test_time_limit_stops_after_an_epoch(tmp_path, tiny_config):
    train, val, _ = _sets(t=6)
    res = train_on_sweeps(train, val, [], tmp_path / "r", config=tiny_config,
                          train=SegTrainConfig(epochs=5, batch_size=4, max_minutes=1e-6))
    assert len(res.history) == 1 and res.best_epoch == 1
    summary = json.loads((tmp_path / "r" / "metrics.json").read_text())
    note = summary["provenance"]["stopped_early"]
    assert note.startswith("after epoch 1 of 5: time limit")
    for path in (res.best_path, res.last_path):  # the saved models say it too, read with the project's reader
        prov = load_segmentation_model(path).provenance
        assert prov["stopped_early"] == note and prov["epoch"] == 1
    assert "val" in load_segmentation_model(res.best_path).provenance


def test_a_full_run_has_no_stopped_early(tmp_path, tiny_config):
    train, _, _ = _sets(t=6)
    res = train_on_sweeps(train, [], [], tmp_path / "r", config=tiny_config,
                          train=SegTrainConfig(epochs=2, batch_size=4, samples_per_epoch=8, max_minutes=60))
    assert len(res.history) == 2
    assert "stopped_early" not in load_segmentation_model(res.last_path).provenance


def test_add_provenance_keeps_the_weights(tmp_path, tiny_config):
    model = new_segmentation_model(tiny_config, seed=3)
    path = save_segmentation_model(model, tmp_path / "m.safetensors", provenance={"epoch": 4})
    add_provenance(path, stopped_early="after epoch 4 of 9")
    back = load_segmentation_model(path)
    assert back.provenance == {"init_seed": 3, "epoch": 4, "stopped_early": "after epoch 4 of 9"}
    ref = model.net.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in back.net.state_dict().items())


def test_checkpoints_keep_the_best_epoch_and_mark_both_files(tmp_path, tiny_config):
    from dc2core.segmentation.train import _Checkpoints

    ckpt = _Checkpoints(tmp_path / "best.safetensors", tmp_path / "last.safetensors", {"seed": 2})
    first, second = new_segmentation_model(tiny_config, seed=1), new_segmentation_model(tiny_config, seed=2)
    ckpt.keep(first, 1, {"patient_dice": 0.8})
    ckpt.keep(second, 2, {"patient_dice": 0.5})  # worse: best stays at epoch 1
    ckpt.stopped_early("after epoch 2 of 9: time limit 1 min")
    assert ckpt.best_epoch == 1 and ckpt.best_val == {"patient_dice": 0.8}
    best, last = load_segmentation_model(ckpt.best_path), load_segmentation_model(ckpt.last_path)
    assert best.provenance == {"init_seed": 1, "seed": 2, "epoch": 1, "val": {"patient_dice": 0.8},
                               "stopped_early": "after epoch 2 of 9: time limit 1 min"}
    assert last.provenance["epoch"] == 2 and last.provenance["stopped_early"] == best.provenance["stopped_early"]
    for model, back in ((first, best), (second, last)):
        ref = model.net.state_dict()
        assert all(torch.equal(v, ref[k]) for k, v in back.net.state_dict().items())
    assert ckpt.provenance["stopped_early"].startswith("after epoch 2")  # metrics.json's copy


def test_field_cut_zeroes_frame_and_mask_beyond_an_arc_through_the_gland():
    """--field-cut: beyond an arc about an apex above the frame, the frame and the mask are 0; the
    arc crosses the gland between its middle row and just below its deepest; off draws nothing."""
    s = 48
    yy, xx = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
    gland = (((yy - 30) / 10.0) ** 2 + ((xx - 24) / 12.0) ** 2 <= 1).float()  # rows 20-40
    y = gland.expand(3, 1, s, s).clone()
    x = torch.full((3, 3, s, s), 0.5) + 0.5 * y
    cfg = AugmentConfig(**LABEL_ONLY, gland_contrast=False, p_cut=1.0)
    p = sample_augment(cfg, 3, torch.Generator().manual_seed(2))
    assert (p["cut"][:, 0] == 1).all() and (p["cut"][:, 2] >= 0.25).all() and (p["cut"][:, 2] <= 1.0).all()
    p["gain"], p["gamma"], p["noise"], p["ramp"] = torch.ones(3), torch.ones(3), torch.zeros(3), torch.zeros(3)
    p["cut"] = torch.tensor([[1.0, 0.0, 0.5], [1.0, 1.0, 0.5], [0.0, 0.5, 0.5]])  # at the middle; below; none
    xa, ya = apply_augment(x, y, p, clip=2.0)
    mid = 30
    assert ya[0, 0, mid + 1:, 24].sum() == 0 and ya[0, 0, mid - 1, 24] == 1   # cut at the gland's middle row
    assert xa[0, :, mid + 1:, 24].abs().sum() == 0 and (xa[0, :, mid - 1, 24] > 0).all()
    # an arc about the apex 24 rows above the top (radius 54): 10.5 columns aside, row 29 is already cut
    assert y[0, 0, mid - 1, 13] == 1 and ya[0, 0, mid - 1, 13] == 0 and ya[0, 0, mid - 2, 13] == 1
    assert torch.equal(ya[1], y[1]) and xa[1, :, 42, 24].abs().sum() == 0     # below the gland: all of it kept
    assert torch.equal(ya[2], y[2]) and torch.equal(xa[2], x[2])              # off: untouched
    # off (the default): nothing drawn, every other part replays
    base = sample_augment(AugmentConfig(), 4, torch.Generator().manual_seed(6))
    on = sample_augment(AugmentConfig(p_cut=0.5), 4, torch.Generator().manual_seed(6))
    for k in ("flip", "zoom", "gain", "contrast", "blur"):
        assert torch.equal(base[k], on[k]), k
    assert (base["cut"] == 0).all()
    with pytest.raises(ValueError, match="p_cut"):
        AugmentConfig(p_cut=1.5)
