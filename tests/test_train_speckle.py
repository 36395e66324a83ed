"""dc2 train-speckle and dc2 calibrate --base SPECKLE.json from the command line: real simulated
sweeps, real files, the model used by dc2 reconstruct in a subprocess; bad inputs refused."""
import json
import subprocess
import sys

import pytest

from dc2core.cli import main
from dc2core.estimators import SpeckleNetEstimator, load_estimator

pytest.importorskip("torch")
SIZE = ["--height", "112", "--width", "144", "--probe-family", "endocavity", "--progress-format", "none"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("spk") / "data"
    assert main(["simulate-dataset", "--out", str(d), "--patients", "4", "--seed", "11", "--frames", "14", *SIZE]) == 0
    return d


@pytest.fixture(scope="module")
def model(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "speckle.json"
    assert main(["train-speckle", "--data", str(dataset), "--out", str(out), "--epochs", "1", "--max-starts", "3",
                 "--width", "8", "--progress-format", "none"]) == 0
    return out


def test_train_speckle_writes_the_model_and_its_network(model):
    d = json.loads(model.read_text())
    assert d["kind"] == "speckle-net" and (model.parent / d["weights"]).is_file()
    assert d["provenance"]["trained_by"] == "dc2 train-speckle" and d["provenance"]["train_sweeps"] >= 1
    est = load_estimator(model)
    assert isinstance(est, SpeckleNetEstimator) and est.width == 8 and len(est.prior_mean) == 3
    assert sorted(p.name for p in model.parent.iterdir()) == ["speckle.json", "speckle.onnx", "speckle.safetensors"]
    assert est.describe()["backend"] == "onnxruntime"  # the export beside it runs on a CPU


def test_calibrate_from_the_model_and_reconstruct_with_it(dataset, model, tmp_path, capsys):
    sweeps = sorted(str(p) for p in dataset.glob("p000[01]_s00.igs.mha"))
    out = tmp_path / "mine.json"
    assert main(["calibrate", *sweeps, "--base", str(model), "--out", str(out), "--epochs", "1",
                 "--progress-format", "none"]) == 0
    assert "fine-tuned for 1 epochs, depth scale" in capsys.readouterr().out
    d = json.loads(out.read_text())
    cal = d["provenance"]["calibration"]
    assert cal["n_sweeps"] == 2 and cal["base"]["path"] == str(model.resolve()) and cal["fine_tuning"]["epochs"] == 1
    assert cal["base"]["provenance"]["trained_by"] == "dc2 train-speckle"  # the base's own provenance, kept
    assert d["provenance"]["trained_by"] == "dc2 train-speckle"  # what it was trained on is kept
    assert len(d["depth_scale"]) == d["n_depths"] and all(v > 0 for v in d["depth_scale"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.json", "mine.onnx", "mine.safetensors"]
    assert "uncertainty" not in d  # two sweeps: no band
    # without --overwrite an existing model (or its network) is refused, nothing changed
    before = out.read_bytes()
    assert main(["calibrate", *sweeps, "--base", str(model), "--out", str(out), "--progress-format", "none"]) == 2
    assert out.read_bytes() == before
    from dc2core.uncertainty import find_drift_model

    assert find_drift_model(load_estimator(out)) is None  # two sweeps: no band
    # three sweeps or more: a drift band from a leave-one-out over them, used by reconstruct's report
    three = sorted(str(p) for p in dataset.glob("p000[012]_s00.igs.mha"))
    banded = tmp_path / "banded.json"
    assert main(["calibrate", *three, "--base", str(model), "--out", str(banded), "--epochs", "0",
                 "--progress-format", "none"]) == 0
    assert "drift band: leave-one-out over the 3 sweeps of dc2 calibrate" in capsys.readouterr().out
    band = find_drift_model(load_estimator(banded))
    assert band is not None and band.n_sweeps == 3 and "speckle-net" in band.calibrated_on
    out = banded
    rec = tmp_path / "rec"
    third = str(dataset / "p0003_s00.igs.mha")
    r = subprocess.run([sys.executable, "-m", "dc2core", "reconstruct", third, "--model", str(out), "--out", str(rec),
                        "--no-segmentation", "--progress-format", "none"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads((rec / "report.json").read_text())
    assert "speckle-net" in json.dumps(report)
    assert report["uncertainty"]["final_drift_mm_p90"] > 0


def test_bad_options_are_refused_with_nothing_written(dataset, model, tmp_path, capsys):
    assert main(["train-speckle", "--data", str(dataset), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "must end in .json" in capsys.readouterr().err
    assert main(["train-speckle", "--data", str(tmp_path), "--out", str(tmp_path / "m.json")]) == 2
    assert "manifest.csv" in capsys.readouterr().err
    s = str(next(dataset.glob("*.igs.mha")))
    assert main(["calibrate", s, "--base", str(model), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "must end in .json" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_train_speckle_leaves_the_test_split_out_and_evaluate_knows_its_cases(dataset, model, tmp_path, capsys):
    """As dc2 train: split train trains, val validates, test is not read (--train-splits train test
    for folders made only to train on); the model lists every sweep it read, and dc2 evaluate
    refuses to score those, also for a model written before (counts only: every row but val)."""
    from dc2core.io.manifest import read_manifest

    rows = read_manifest(dataset)
    prov = json.loads(model.read_text())["provenance"]
    assert prov["train_splits"] == ["train"]
    assert sorted((c["case"], c["split"], c["path"]) for c in prov["cases"]) == sorted(
        (r["case"], r["split"], r["path"]) for r in rows if r["split"] in ("train", "val"))
    assert prov["train_sweeps"] == sum(r["split"] == "train" for r in rows) and "test" in {r["split"] for r in rows}
    ev = ["evaluate", "--model", str(model), "--data", str(dataset), "--no-plots", "--progress-format", "none"]
    assert main(ev + ["--out", str(tmp_path / "test")]) == 0  # the test split: never seen
    assert json.loads((tmp_path / "test" / "summary.json").read_text())["leakage"]["overlap"] == []
    capsys.readouterr()
    assert main(ev + ["--split", "val", "--out", str(tmp_path / "no")]) == 2
    assert "(val)" in capsys.readouterr().err and not (tmp_path / "no").exists()
    # a model of the old rule records counts only: its folder's test rows were trained on
    legacy = json.loads(model.read_text())
    legacy["provenance"] = {k: v for k, v in legacy["provenance"].items() if k not in ("cases", "train_splits")}
    legacy["weights"] = str(model.with_suffix(".safetensors"))
    (tmp_path / "legacy.json").write_text(json.dumps(legacy))
    assert main(["evaluate", "--model", str(tmp_path / "legacy.json"), "--data", str(dataset), "--no-plots",
                 "--progress-format", "none", "--out", str(tmp_path / "no")]) == 2
    assert "(train)" in capsys.readouterr().err
    # --train-splits train test: the log says which splits trained
    both = tmp_path / "both.json"
    assert main(["train-speckle", "--data", str(dataset), "--out", str(both), "--epochs", "1", "--max-starts", "2",
                 "--width", "8", "--train-splits", "train", "test", "--progress-format", "none"]) == 0
    cap = capsys.readouterr()
    assert "training on split test+train" in cap.err and "(split test+train)" in cap.out and "left out" not in cap.out
    assert json.loads(both.read_text())["provenance"]["train_sweeps"] == sum(r["split"] != "val" for r in rows)
