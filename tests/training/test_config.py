"""Presets, TOML loading, CLI-style overrides and the checkpoint dict round trip."""
import pytest

from dc2core.config import METHODS, Config, ModelConfig, TrainConfig, preset
from dc2core.errors import DC2Error


def test_paper_preset_matches_the_paper():
    c = preset("paper")
    assert (c.model.blocks, c.model.cardinality, c.model.widths[0], c.model.size, c.model.n_frames) == \
        ((3, 4, 6, 3), 32, 128, 224, 7)
    t = c.train
    assert (t.lr, t.lr_decay, t.lr_decay_every, t.batch_size, t.epochs) == (1e-4, 0.9, 5, 48, 100)
    assert (t.w_mse, t.w_corr, t.w_margin, t.margin) == (5.0, 1.0, 1.0, 0.25)
    assert c.preprocess.size == 224 and c.preprocess.mode == "pixels"


@pytest.mark.parametrize("name", ["paper", "small"])
def test_dict_round_trip(name):
    c = preset(name)
    assert Config.from_dict(c.to_dict()) == c


def test_toml_over_a_preset(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[model]\nmethod = "dclnet"\nn_frames = 5\nsize = 48\n[train]\nmargin = 0.5\nepochs = 3\n'
                 '[preprocess]\nmode = "mm"\n')
    c = Config.from_toml(p, preset="small")
    assert (c.model.method, c.model.n_frames, c.model.size, c.preprocess.size) == ("dclnet", 5, 48, 48)
    assert (c.train.margin, c.train.epochs, c.preprocess.mode) == (0.5, 3, "mm")
    assert c.model.blocks == preset("small").model.blocks


@pytest.mark.parametrize("text,match", [("[model]\nn_frames = 1\n", "n_frames"), ("[modle]\nx = 1\n", "unknown"),
                                        ("[train]\nlrr = 1\n", "unknown"), ("not toml ===", "TOML")])
def test_bad_toml(tmp_path, text, match):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(DC2Error, match=match):
        Config.from_toml(p)


def test_override_and_method_loss_terms():
    c = preset("small").override(model={"method": "cnn3d_n2"}, train={"epochs": 2})
    assert c.model.n_frames == 2 and c.train.epochs == 2 and not c.model.use_attention
    for m, spec in METHODS.items():
        w = c.train.loss_weights(m)
        assert (w[1] > 0, w[2] > 0) == (spec.corr, spec.margin)
    with pytest.raises(ValueError, match="unknown"):
        c.override(train={"epoch": 3})
    with pytest.raises(ValueError, match="differs"):
        Config(model=ModelConfig(size=64), preprocess=preset("paper").preprocess)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")


@pytest.mark.parametrize("kw", [{"lr": 0}, {"lr_decay": 1.5}, {"batch_size": 1}, {"cases_per_batch": 60},
                                {"epochs": 0}, {"w_corr": -1}, {"reverse_aug": 2}])
def test_bad_train_config(kw):
    with pytest.raises(ValueError):
        TrainConfig(**kw)


def test_a_run_saved_before_precise_bn_resumes_without_it():
    from dc2core.cli.train import resume_config
    from dc2core.config import preset

    d = preset("small").to_dict()
    new = resume_config(d)
    assert new.train.precise_bn_batches == 32
    for key in ("precise_bn_batches", "mirror_aug"):
        del d["train"][key]
    old = resume_config(d)
    assert old.train.precise_bn_batches == 0 and old.train.mirror_aug == 0.0
    assert old.model == new.model and old.train.lr == new.train.lr
