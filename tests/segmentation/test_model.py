"""Segmentation network shapes, config validation and the safetensors checkpoint."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dc2core.errors import ModelError
from dc2core.runtime import setup_torch
from dc2core.segmentation import SegConfig, load_segmentation_model, new_segmentation_model, save_segmentation_model
from dc2core.segmentation import model as model_mod

torch = setup_torch()

SHAPES = [  # (size, context, channels, strides)
    (32, 0, (4, 8, 16), (2, 2)),
    (32, 1, (4, 8, 16), (2, 2)),
    (64, 2, (4, 8, 16, 32), (2, 2, 2)),
    (48, 1, (4, 8), (2,)),
]


@pytest.mark.parametrize("size,context,channels,strides", SHAPES)
def test_network_shape(size, context, channels, strides):
    cfg = SegConfig(size=size, context=context, channels=channels, strides=strides)
    m = new_segmentation_model(cfg)
    m.net.eval()
    with torch.no_grad():
        y = m.net(torch.zeros(2, 2 * context + 1, size, size))
    assert cfg.in_channels == 2 * context + 1
    assert tuple(y.shape) == (2, 1, size, size)


def test_default_model_is_small():
    m = new_segmentation_model(SegConfig())
    assert 100_000 < m.n_parameters < 2_000_000  # a few MB of float32 weights


BAD = [
    dict(size=4),
    dict(context=-1),
    dict(channels=(8,), strides=()),
    dict(channels=(8, 16), strides=(2, 2)),
    dict(size=30, channels=(4, 8, 16), strides=(2, 2)),  # 30 not divisible by 4
    dict(normalisation="zscore"),
    dict(percentile=0),
    dict(clip=0),
]


@pytest.mark.parametrize("kwargs", BAD)
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError):
        SegConfig(**kwargs)


def test_init_is_seeded(tiny_config):
    a = new_segmentation_model(tiny_config, seed=3).net.state_dict()
    b = new_segmentation_model(tiny_config, seed=3).net.state_dict()
    c = new_segmentation_model(tiny_config, seed=4).net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_checkpoint_round_trip(tmp_path, tiny_config):
    m = new_segmentation_model(tiny_config, seed=1)
    # make BatchNorm running statistics non-trivial so they are checked too
    m.net.train()
    with torch.no_grad():
        m.net(torch.rand(4, tiny_config.in_channels, 32, 32))
    path = save_segmentation_model(m, tmp_path / "seg.safetensors", provenance={"note": "test"})
    back = load_segmentation_model(path)
    assert back.config == tiny_config
    assert back.provenance["note"] == "test" and back.provenance["init_seed"] == 1
    assert not back.net.training
    m.net.eval()
    x = torch.rand(3, tiny_config.in_channels, 32, 32)
    with torch.no_grad():
        assert torch.equal(m.net(x), back.net(x))
    # the header is plain JSON readable by any safetensors tool
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()["dc2"])
    assert header["format"] == "dc2-segmentation" and header["config"]["size"] == 32


def test_file_version_is_the_lowest_that_describes_the_model(tmp_path, tiny_config):
    from dataclasses import replace

    from safetensors import safe_open
    from safetensors.torch import save_file

    def version(path):
        with safe_open(str(path), framework="pt") as f:
            return json.loads(f.metadata()["dc2"])["version"]

    plain = save_segmentation_model(new_segmentation_model(tiny_config), tmp_path / "plain.safetensors")
    assert version(plain) == 1  # what older dc2 reads as before
    stepped = replace(tiny_config, context=2, context_step=3)
    path = save_segmentation_model(new_segmentation_model(stepped), tmp_path / "stepped.safetensors")
    assert version(path) == 2  # an older dc2 refuses it instead of feeding adjacent frames
    assert load_segmentation_model(path).config == stepped
    with safe_open(str(path), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["dc2"])
    header["version"] = 3
    save_file(tensors, str(tmp_path / "future.safetensors"), metadata={"dc2": json.dumps(header)})
    with pytest.raises(ModelError, match="version 3 is newer"):
        load_segmentation_model(tmp_path / "future.safetensors")


def test_save_refuses_to_overwrite(tmp_path, tiny_config):
    from dc2core.errors import OutputExistsError

    m = new_segmentation_model(tiny_config)
    p = save_segmentation_model(m, tmp_path / "seg.safetensors")
    with pytest.raises(OutputExistsError):
        save_segmentation_model(m, p)
    save_segmentation_model(m, p, overwrite=True)


def _corrupt_variants(tmp_path, good):
    raw = good.read_bytes()
    (tmp_path / "garbage.safetensors").write_bytes(b"\x00\x01not a checkpoint" * 50)
    (tmp_path / "truncated.safetensors").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "empty.safetensors").write_bytes(b"")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(3)}, str(tmp_path / "foreign.safetensors"))  # no dc2 metadata
    save_file({"w": torch.zeros(3)}, str(tmp_path / "wrongformat.safetensors"),
              metadata={"dc2": json.dumps({"format": "dc2-motion", "config": {}})})
    save_file({"w": torch.zeros(3)}, str(tmp_path / "badjson.safetensors"), metadata={"dc2": "{not json"})
    # right metadata, wrong tensors
    meta = {"dc2": json.dumps({"format": "dc2-segmentation", "version": 1,
                               "config": SegConfig(size=32, channels=(4, 8, 16), strides=(2, 2)).to_dict()})}
    save_file({"w": torch.zeros(3)}, str(tmp_path / "mismatch.safetensors"), metadata=meta)
    return ["garbage", "truncated", "empty", "foreign", "wrongformat", "badjson", "mismatch"]


def test_corrupt_checkpoints_refused(tmp_path, tiny_config):
    good = save_segmentation_model(new_segmentation_model(tiny_config), tmp_path / "good.safetensors")
    for name in _corrupt_variants(tmp_path, good):
        path = tmp_path / f"{name}.safetensors"
        with pytest.raises(ModelError) as ei:
            load_segmentation_model(path)
        assert str(path) in str(ei.value), name


def test_missing_file_says_how_to_train(tmp_path):
    with pytest.raises(ModelError, match="train-segmentation"):
        load_segmentation_model(tmp_path / "nope.safetensors")


def test_missing_bundled_model_says_how_to_train(tmp_path, monkeypatch):
    monkeypatch.setattr(model_mod, "BUNDLED", tmp_path / "prostate_seg.safetensors")
    with pytest.raises(ModelError, match="train-segmentation"):
        load_segmentation_model(None)


def test_bundled_model_loads():
    m = load_segmentation_model(None)  # tracked in the repository: its absence is a failure
    assert m.config.in_channels >= 1 and m.n_parameters > 0
    assert m.provenance.get("val") is not None
    assert isinstance(np.float64(m.provenance["val"]["patient_dice"]), np.floating)
