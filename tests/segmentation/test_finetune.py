"""Fine-tuning a segmentation network (`dc2 train-segmentation --init MODEL`): the run starts from
the file's weights, takes its architecture, records it in the provenance, and refuses bad files
and disagreeing architecture flags with one line, exit 2, nothing written."""
from __future__ import annotations

import hashlib
import json

import pytest

from seg_testlib import disc_sweep, masked_dataset
from dc2core.cli import main
from dc2core.errors import ModelError
from dc2core.runtime import setup_torch
from dc2core.segmentation import (SegConfig, SegTrainConfig, load_segmentation_model, new_segmentation_model,
                                  save_segmentation_model)
from dc2core.segmentation.model import BUNDLED, fine_tuning_start
from dc2core.segmentation.train import train_on_sweeps

torch = setup_torch()

#: Every SegConfig field away from its default, so "taken from the file" cannot pass by accident.
ODD = SegConfig(size=32, context=0, channels=(4, 8), strides=(2,), num_res_units=2, percentile=98.0, clip=1.5)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _odd_model(path):
    """A valid init file of the ODD architecture whose own provenance says it was fine-tuned."""
    model = new_segmentation_model(ODD, seed=3)
    save_segmentation_model(model, path, provenance={"data": "/elsewhere/data", "epochs": 7, "val": {"x": 1},
                                                     "init": {"path": "/a/b.safetensors", "sha256": "ab" * 32}})
    return path


def test_fine_tuning_starts_from_the_init_weights(tmp_path, tiny_config):
    train = [(f"p{i}", disc_sweep(i, t=12)) for i in range(3)]
    val = [("v0", disc_sweep(10, t=12))]
    first = train_on_sweeps(train, val, [], tmp_path / "first", config=tiny_config,
                            train=SegTrainConfig(epochs=4, batch_size=6, lr=3e-2, seed=0))
    init = first.last_path
    still = SegTrainConfig(epochs=1, batch_size=6, lr=1e-9, min_lr=0.0, seed=0)  # the weights barely move
    ft = train_on_sweeps(train, val, [], tmp_path / "ft", train=still, init=init)
    scratch = train_on_sweeps(train, val, [], tmp_path / "scratch", config=tiny_config, train=still)

    def params(model):
        return {k: v.detach() for k, v in model.net.named_parameters()}

    trained, tuned = params(load_segmentation_model(init)), params(load_segmentation_model(ft.last_path))
    fresh = params(new_segmentation_model(tiny_config, seed=0))
    assert all(torch.allclose(tuned[k], trained[k], rtol=0, atol=1e-6) for k in trained)
    # ... and the trained weights are far from the seed's fresh ones (which a run ignoring init would keep)
    assert max(float((trained[k] - fresh[k]).abs().max()) for k in trained) > 0.05
    # the loss picks up where the first run left off (1.06 vs 1.13 here), not where a fresh network starts (1.70)
    assert ft.history[0]["train_loss"] < 1.1 * first.history[-1]["train_loss"]
    assert ft.history[0]["train_loss"] < 0.7 * scratch.history[0]["train_loss"]
    assert ft.history[0]["val_patient_dice"] > 0.6

    prov = load_segmentation_model(ft.best_path).provenance
    assert prov["init"]["path"] == str(init.resolve()) and prov["init"]["sha256"] == _sha(init)
    assert prov["init"]["provenance"]["epochs"] == 4 and prov["init"]["provenance"]["epoch"] == 4
    assert "init_seed" not in prov and "init" not in load_segmentation_model(scratch.best_path).provenance
    assert json.loads((tmp_path / "ft" / "metrics.json").read_text())["provenance"]["init"] == prov["init"]


def test_the_api_refuses_a_config_that_differs_from_the_init_file(tmp_path, tiny_config):
    init = _odd_model(tmp_path / "odd.safetensors")
    assert fine_tuning_start(init, config=ODD).config == ODD
    with pytest.raises(ModelError, match=r"context 0 in the file, 1 asked for"):
        fine_tuning_start(init, config=tiny_config)
    with pytest.raises(ModelError, match="differs"):
        train_on_sweeps([("p", disc_sweep(0, t=4))], [], [], tmp_path / "r", config=tiny_config, init=init)
    assert not (tmp_path / "r").exists()


def test_the_bundled_model_is_a_valid_start():
    start = fine_tuning_start(BUNDLED)
    assert start.config == load_segmentation_model(None).config
    assert start.provenance["init"]["sha256"] == _sha(BUNDLED) and start.provenance["init"]["provenance"]["epochs"] > 0


def _cli(data, out, *extra):
    return main(["train-segmentation", "--data", str(data), "--out", str(out), "--epochs", "1", "--batch-size", "4",
                 "--threads", "1", "--progress-format", "none", *extra])


def test_cli_takes_the_architecture_from_the_init_file(tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    init = _odd_model(tmp_path / "odd.safetensors")
    out = tmp_path / "run"
    assert _cli(data, out, "--init", str(init), "--size", "32") == 0  # a flag that agrees is accepted
    captured = capsys.readouterr()
    assert f"fine-tuning {init} (size 32, context 0, channels 4,8)" in captured.err
    assert json.loads(captured.out)["best_epoch"] == 1
    model = load_segmentation_model(out / "best.safetensors")
    assert model.config == ODD
    init_rec = model.provenance["init"]
    assert init_rec["sha256"] == _sha(init) and init_rec["path"] == str(init.resolve())
    assert init_rec["provenance"] == {"data": "/elsewhere/data", "epochs": 7, "init_sha256": "ab" * 32}
    assert model.provenance["epochs"] == 1 and "init_seed" not in model.provenance and "val" in model.provenance


def _motion_model(tmp_path):
    from dc2core.checkpoint import BUNDLED  # the bundled motion network

    return BUNDLED


def _corrupt(tmp_path):
    p = tmp_path / "junk.safetensors"
    p.write_bytes(b"this is not a safetensors file at all")
    return p


def _truncated(tmp_path):
    whole = _odd_model(tmp_path / "whole.safetensors").read_bytes()
    p = tmp_path / "cut.safetensors"
    p.write_bytes(whole[:len(whole) // 2])
    return p


def _no_metadata(tmp_path):
    from safetensors.torch import save_file

    p = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(p))
    return p


@pytest.mark.parametrize("make, phrase", [
    (lambda tmp: tmp / "absent.safetensors", "segmentation model file not found"),
    (_corrupt, "not a readable safetensors checkpoint"),
    (_truncated, "not a readable safetensors checkpoint"),
    (_no_metadata, "not a DC2 segmentation model (the safetensors header has no 'dc2' metadata)"),
    (_motion_model, "not a DC2 segmentation model (it is a DC2 motion model"),
])
def test_cli_refuses_a_bad_init_file(make, phrase, tmp_path, capsys):
    init = make(tmp_path)
    before = sorted(tmp_path.iterdir())
    out = tmp_path / "run"
    # --data does not exist: the init file is refused before any data is read
    assert _cli(tmp_path / "nodata", out, "--init", str(init)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"dc2: error: --init: {init}: ") and phrase in err[0], err[0]
    assert not out.exists() and sorted(tmp_path.iterdir()) == before


@pytest.mark.parametrize("flag, value, found", [("--size", "64", "32"), ("--context", "1", "0"),
                                                ("--channels", "4,8,16", "4,8")])
def test_cli_refuses_an_architecture_flag_that_disagrees(flag, value, found, tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    init = _odd_model(tmp_path / "odd.safetensors")
    out = tmp_path / "run"
    assert _cli(data, out, "--init", str(init), flag, value) == 2
    err = capsys.readouterr().err.strip().splitlines()
    field = flag[2:]
    assert err == [f"dc2: error: {flag} {value} disagrees with the --init model {init}, whose {field} is {found}; "
                   f"the architecture comes from --init (drop {flag})"]
    assert not out.exists()


def test_the_report_names_the_model_and_what_it_was_fine_tuned_from(tmp_path):
    from dc2core.segmentation.model import SegmentationModel, load_segmentation_model
    from dc2core.segmentation.volume import model_summary

    bundled = model_summary(load_segmentation_model(None))
    # the seventh version is the sixth fine-tuned (docs/segmentation.md, "A field cut"): it says so
    assert bundled["bundled"] and bundled["members"] >= 1
    assert bundled["fine_tuned_from"]["sha256"] == "6292644e092e1f2f76be78ac7702ed653d6ca11afafc696d8b427a82cc547e43"
    assert "sixth version" in bundled["fine_tuned_from"]["path"]
    tuned = SegmentationModel(net=None, config=None, source=str(tmp_path / "best.safetensors"),
                              provenance={"init": {"path": "/m/prostate_seg.safetensors", "sha256": "ab" * 32,
                                                   "provenance": {"data": "x"}}})
    s = model_summary(tuned)
    assert not s["bundled"] and s["path"].endswith("best.safetensors")
    assert s["fine_tuned_from"] == {"path": "/m/prostate_seg.safetensors", "sha256": "ab" * 32}
