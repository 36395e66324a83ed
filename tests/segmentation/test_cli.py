"""`dc2 train-segmentation` end to end on a tiny dataset written by the tests."""
from __future__ import annotations

import json

import numpy as np

from seg_testlib import masked_dataset
from dc2core.cli import main


def test_cli_trains_one_epoch_and_writes_a_checkpoint(tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    out = tmp_path / "run"
    rc = main(["train-segmentation", "--data", str(data), "--out", str(out), "--epochs", "1", "--size", "32",
               "--channels", "4,8,16", "--batch-size", "4", "--threads", "1", "--progress-format", "none"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["best_epoch"] == 1 and 0 <= printed["test"]["patient_dice"] <= 1
    from dc2core.segmentation import load_segmentation_model

    m = load_segmentation_model(out / "best.safetensors")
    assert m.config.size == 32 and m.config.channels == (4, 8, 16) and m.config.context == 1
    assert m.provenance["n_train_sweeps"] == 2
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["val"]["n_patients"] == 1
    from dc2core.segmentation.augment import AugmentConfig

    assert m.provenance["augment"]["gland_contrast"] == AugmentConfig.gland_contrast   # the defaults, recorded
    assert m.provenance["augment"]["rim_attenuation"] == AugmentConfig.rim_attenuation


def test_cli_switches_the_label_augmentation(tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    out = tmp_path / "run"
    rc = main(["train-segmentation", "--data", str(data), "--out", str(out), "--epochs", "1", "--size", "32",
               "--channels", "4,8,16", "--batch-size", "4", "--threads", "1", "--progress-format", "none",
               "--no-gland-contrast", "--rim-attenuation", "--zoom", "0.2", "--shift", "0.15", "--depth-ramp", "1.0"])
    assert rc == 0
    aug = json.loads((out / "metrics.json").read_text())["train"]["augment"]
    assert aug["gland_contrast"] is False and aug["rim_attenuation"] is True and aug["contrast"] == [0.5, 1.6]
    assert (aug["zoom"], aug["shift"], aug["ramp"]) == (0.2, 0.15, 1.0)
    # a ramp that would make the gain negative is refused before any data is read
    rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "bad"), "--depth-ramp", "2.5",
               "--progress-format", "none"])
    assert rc == 2 and "ramp 2.5" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    # the same RUN again is refused, with one line and exit code 2
    rc = main(["train-segmentation", "--data", str(data), "--out", str(out), "--epochs", "1", "--size", "32",
               "--channels", "4,8,16", "--progress-format", "none"])
    assert rc == 2 and "exists already" in capsys.readouterr().err


def test_cli_trains_a_texture_model_and_keeps_it_when_fine_tuning(tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    out = tmp_path / "run"
    base = ["--epochs", "1", "--batch-size", "4", "--threads", "1", "--progress-format", "none"]
    rc = main(["train-segmentation", "--data", str(data), "--out", str(out), "--size", "32", "--channels", "4,8,16",
               "--texture-mm", "1,2.5", "--no-texture-contrast", *base])
    assert rc == 0
    from dc2core.segmentation import load_segmentation_model

    m = load_segmentation_model(out / "best.safetensors")
    assert m.config.texture_mm == (1.0, 2.5) and m.config.in_channels == 4
    assert m.provenance["augment"]["texture_contrast"] is False
    capsys.readouterr()
    # fine-tuning keeps the channel; a disagreeing --texture-mm is refused before any data is read
    rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "ft"), "--init",
               str(out / "best.safetensors"), "--texture-mm", "1,2", *base])
    err = capsys.readouterr().err
    assert rc == 2 and "--texture-mm 1.0,2.0 disagrees" in err and "1.0,2.5" in err and not (tmp_path / "ft").exists()
    rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "ft"), "--init",
               str(out / "best.safetensors"), *base])
    assert rc == 0 and load_segmentation_model(tmp_path / "ft" / "best.safetensors").config.texture_mm == (1.0, 2.5)
    for bad in ("1", "0,2", "a,b", "1,-2"):
        try:
            rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "bad"), "--texture-mm", bad,
                       "--progress-format", "none"])
        except SystemExit as e:  # argparse's usage error
            rc = e.code
        assert rc == 2 and "must be two" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_cli_reports_bad_input(tmp_path, capsys):
    rc = main(["train-segmentation", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--progress-format", "none"])
    assert rc == 2 and "manifest.csv" in capsys.readouterr().err
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,mask_path\nc,p,train,x.mha,m.mha\n")
    rc = main(["train-segmentation", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--size", "30",
               "--progress-format", "none"])
    assert rc == 2 and "divisible" in capsys.readouterr().err


def test_cli_help_is_light():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c",
                        "import sys; from dc2core.cli import train_segmentation as t; "
                        "print('torch' in sys.modules)"], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "False"


def test_cli_trains_a_model_with_a_context_step_and_segments_with_it(tmp_path, capsys):
    data = masked_dataset(tmp_path / "data")
    out = tmp_path / "run"
    base = ["--epochs", "1", "--batch-size", "4", "--threads", "1", "--progress-format", "none"]
    rc = main(["train-segmentation", "--data", str(data), "--out", str(out), "--size", "32", "--channels", "4,8,16",
               "--context", "2", "--context-step", "3", *base])
    assert rc == 0
    from dc2core.io import read_sweep
    from dc2core.segmentation import load_segmentation_model, predict_probabilities

    m = load_segmentation_model(out / "best.safetensors")
    assert (m.config.context, m.config.context_step, m.config.in_channels) == (2, 3, 5)
    row = next(p for p in sorted(data.rglob("*.mha")) if "_mask" not in p.name)
    probs = np.asarray(predict_probabilities(m, read_sweep(row)))
    assert probs.ndim == 3 and np.isfinite(probs).all() and 0 <= probs.min() and probs.max() <= 1
    capsys.readouterr()
    rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "ft"), "--init",
               str(out / "best.safetensors"), "--context-step", "2", *base])
    err = capsys.readouterr().err
    assert rc == 2 and "--context-step 2 disagrees" in err and not (tmp_path / "ft").exists()
    for bad in ("0", "-1", "x"):
        try:
            rc = main(["train-segmentation", "--data", str(data), "--out", str(tmp_path / "bad"), "--context-step", bad,
                       "--progress-format", "none"])
        except SystemExit as e:  # argparse's usage error
            rc = e.code
        assert rc == 2 and not (tmp_path / "bad").exists()
