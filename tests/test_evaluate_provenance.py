"""dc2 evaluate against what a model was made from: cases a model was trained, validated or
calibrated on refused (or scored and flagged with --allow-training-data), the estimator's warnings
kept per case, the hybrid of --method hybrid fitted with dc2 calibrate's checks and provenance,
dc2 train --init recording its base, and the summary taking every case's metrics. Real simulated
sweeps and files; one evaluation in a subprocess."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.errors import FileFormatError

SMALL = ["--height", "112", "--width", "144", "--probe-family", "endocavity", "--progress-format", "none"]


@pytest.fixture(scope="module")
def sw(tmp_path_factory):
    """Tracked sweeps of one probe setting (e1-e4), two deeper ones (d1, d2: another pixel spacing),
    a short one, a 240 x 320 default-probe sweep inside the bundled network's ranges, and e3
    copied to another folder without its mask file."""
    d = tmp_path_factory.mktemp("sw")
    out = {}
    for k in range(1, 5):
        out[f"e{k}"] = d / f"e{k}.igs.mha"
        assert main(["simulate", "--out", str(out[f"e{k}"]), "--seed", str(k), "--frames", "14", *SMALL]) == 0
    for k in (1, 2):
        out[f"d{k}"] = d / f"d{k}.igs.mha"
        assert main(["simulate", "--out", str(out[f"d{k}"]), "--seed", str(10 + k), "--frames", "14", *SMALL,
                     "--probe", "depth_mm=80"]) == 0
    out["short"] = d / "short.igs.mha"
    assert main(["simulate", "--out", str(out["short"]), "--seed", "20", "--frames", "6", *SMALL]) == 0
    out["wide"] = d / "wide.igs.mha"
    assert main(["simulate", "--out", str(out["wide"]), "--seed", "21", "--frames", "12", "--height", "240",
                 "--width", "320", "--default-probe", "--progress-format", "none"]) == 0
    (d / "nomask").mkdir()
    out["nomask"] = d / "nomask" / "e3.igs.mha"
    shutil.copyfile(out["e3"], out["nomask"])
    return out


def dataset(folder, rows):
    """A dataset folder whose manifest lists (case, split, sweep path) rows (absolute paths)."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["case,patient,split,path"] + [f"{c},p_{c},{s},{p}" for c, s, p in rows]
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder


def evaluate(*args):
    return main(["evaluate", *map(str, args), "--no-plots", "--progress-format", "none"])


# -- F8: the summary takes every case's metrics -------------------------------------------------

def test_summarize_is_over_the_union_of_the_cases_keys():
    from dc2core.metrics import summarize

    rows = [{"case": "a", "final_drift_mm": 1.0, "ok": True},
            {"case": "b", "final_drift_mm": 3.0, "dice": 0.8, "corr_tz": float("nan")}]
    s = summarize(rows)
    assert list(s) == ["final_drift_mm", "dice", "corr_tz"]  # the union, in order; no strings, no bools
    assert s["final_drift_mm"] == {"mean": 2.0, "std": pytest.approx(np.sqrt(2)), "n": 2}
    assert s["dice"] == {"mean": 0.8, "std": None, "n": 1}  # one case: the std is undefined
    assert s["corr_tz"] == {"mean": None, "std": None, "n": 0}


def test_dice_is_summarised_when_the_first_case_has_no_masks(sw, tmp_path):
    data = dataset(tmp_path / "data", [("e1", "train", sw["e1"]), ("e2", "train", sw["e2"]),
                                        ("bare", "test", sw["nomask"]), ("e4", "test", sw["e4"])])
    assert evaluate("--method", "linear", "--data", data, "--out", tmp_path / "ev") == 0
    cases = json.loads((tmp_path / "ev" / "cases.json").read_text())
    assert "dice" not in cases[0] and "dice" in cases[1]
    s = json.loads((tmp_path / "ev" / "summary.json").read_text())["summary"]
    assert s["dice"]["n"] == 1 and s["dice"]["mean"] == pytest.approx(cases[1]["dice"]) and s["dice"]["std"] is None
    assert s["volume_error_cc"]["n"] == 1 and s["final_drift_mm"]["n"] == 2 and s["final_drift_mm"]["std"] > 0
    csv = (tmp_path / "ev" / "summary.csv").read_text().splitlines()
    assert any(line.startswith("dice,") for line in csv)


# -- F5: the estimator's warnings ----------------------------------------------------------------

def test_the_estimators_warnings_are_kept_per_case_and_printed_once(sw, tmp_path):
    """A hybrid calibrated on e1, e2 warns on the deeper sweeps (another pixel spacing): each case's
    warnings in cases.json / cases.csv, their count in summary.json, each message once on stderr."""
    model = tmp_path / "probe.json"
    assert main(["calibrate", str(sw["e1"]), str(sw["e2"]), "--out", str(model), "--progress-format", "none"]) == 0
    data = dataset(tmp_path / "data", [("d1", "test", sw["d1"]), ("d2", "test", sw["d2"]), ("e3", "test", sw["e3"])])
    out = tmp_path / "ev"
    r = subprocess.run([sys.executable, "-m", "dc2core", "evaluate", "--model", str(model), "--data", str(data),
                        "--out", str(out), "--no-plots", "--progress-format", "none"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    phrase = "differs from the calibration's"
    assert r.stderr.count(phrase) == 1, r.stderr  # the same message for d1 and d2: printed once
    assert "estimator warning(s) on" in r.stderr
    cases = {c["case"]: c for c in json.loads((out / "cases.json").read_text())}
    assert [w for w in cases["d1"]["warnings"] if phrase in w] == [w for w in cases["d2"]["warnings"] if phrase in w]
    assert any(phrase in w for w in cases["d1"]["warnings"]) and not any(phrase in w for w in cases["e3"]["warnings"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["warnings"]["n"] == sum(len(c["warnings"]) for c in cases.values()) >= 2
    by = {b["warning"]: b["cases"] for b in summary["warnings"]["by_message"]}
    assert [c for w, c in by.items() if phrase in w] == [["d1", "d2"]]
    assert "warnings" in (out / "cases.csv").read_text().splitlines()[0].split(",")
    assert summary["leakage"]["overlap"] == [] and summary["leakage"]["recorded_sweeps"] == 2


def test_the_hybrid_of_evaluate_method_is_checked_and_recorded_as_dc2_calibrate_does(sw, tmp_path, capsys):
    from dc2core.io import read_sweep

    data = dataset(tmp_path / "one", [("e1", "train", sw["e1"]), ("e2", "train", sw["e2"]), ("d1", "test", sw["d1"])])
    out = tmp_path / "ev"
    assert evaluate("--method", "hybrid", "--data", data, "--out", out) == 0
    prov = json.loads((out / "estimator.json").read_text())["provenance"]
    assert prov["calibrated_by"] == "dc2 evaluate --method hybrid" and prov["split"] == "train"
    assert [s["path"] for s in prov["sweeps"]] == [str(sw["e1"].resolve()), str(sw["e2"].resolve())]
    assert [s["name"] for s in prov["sweeps"]] == ["e1", "e2"] and prov["frame_size"] == [112, 144]
    np.testing.assert_allclose(prov["pixel_spacing_mm"], read_sweep(sw["e1"]).spacing)
    assert prov["probe"]["family"] == "endocavity" and len(prov["tilt_lever_mm"]) == 2
    # its spacing check now works: the deeper test sweep is warned about, here and when reused as --model
    phrase = "differs from the calibration's"
    assert any(phrase in w for w in json.loads((out / "cases.json").read_text())[0]["warnings"])
    assert evaluate("--model", out / "estimator.json", "--data", data, "--out", tmp_path / "again") == 0
    assert any(phrase in w for w in json.loads((tmp_path / "again" / "cases.json").read_text())[0]["warnings"])
    # a training split of two pixel spacings is refused as dc2 calibrate refuses it, nothing written ...
    mixed = dataset(tmp_path / "mixed", [("e1", "train", sw["e1"]), ("d2", "train", sw["d2"]),
                                         ("e3", "test", sw["e3"])])
    capsys.readouterr()
    assert evaluate("--method", "hybrid", "--data", mixed, "--out", tmp_path / "no") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pixel spacing is" in err[0] and str(sw["d2"]) in err[0]
    assert "--allow-mixed-settings" in err[0]
    assert not (tmp_path / "no").exists()
    # ... unless asked for: then it records the range, and warns outside it
    assert evaluate("--method", "hybrid", "--data", mixed, "--out", tmp_path / "mix", "--allow-mixed-settings") == 0
    mp = json.loads((tmp_path / "mix" / "estimator.json").read_text())["provenance"]
    lo, hi = sorted([read_sweep(sw["e1"]).spacing[0], read_sweep(sw["d2"]).spacing[0]])
    assert mp["pixel_spacing_mm"] is None and mp["pixel_spacing_mm_range"] == pytest.approx([lo, hi])
    from dc2core.estimators import load_estimator

    hyb = load_estimator(tmp_path / "mix" / "estimator.json")
    assert hyb._probe_warnings(read_sweep(sw["e3"])) == []
    assert "outside the training range" in hyb._probe_warnings(read_sweep(sw["wide"]))[0]
    # a sweep shorter than dc2 calibrate's 10 frames is refused too
    short = dataset(tmp_path / "short", [("e1", "train", sw["e1"]), ("s", "train", sw["short"]),
                                         ("e3", "test", sw["e3"])])
    assert evaluate("--method", "hybrid", "--data", short, "--out", tmp_path / "no") == 2
    assert "has 6 frames" in capsys.readouterr().err
    # and --split train would score the sweeps it is fitted on
    assert evaluate("--method", "linear", "--data", data, "--split", "train", "--out", tmp_path / "no") == 2
    assert "2 of the 2 train cases were seen by the model" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


def test_evaluate_checks_every_test_sweep_before_it_estimates_any(sw, tmp_path, capsys):
    """A test sweep too short for the estimator's window, or missing, stops the run at its start with
    every such sweep named (not after the others were estimated), and nothing is written."""
    from dc2core.estimators import load_estimator
    from dc2core.estimators.base import frames_needed
    from dc2core.checkpoint import BUNDLED

    def bundled_path(name):
        return BUNDLED.parent / name

    model = bundled_path("dc2net_small_registered.json")
    assert frames_needed(load_estimator(model)) == 7  # the network's window, through the registration wrapper
    assert frames_needed(load_estimator(bundled_path("dc2net_speckle_blend.json"))) == 7
    data = dataset(tmp_path / "d", [("e1", "test", sw["e1"]), ("s", "test", sw["short"]),
                                    ("m", "test", tmp_path / "gone.igs.mha"), ("e2", "test", sw["e2"])])
    assert evaluate("--model", model, "--data", data, "--out", tmp_path / "no") == 2
    err = capsys.readouterr().err
    assert "2 of 4 test sweeps cannot be scored" in err and "s: " in err and "the sweep has 6" in err
    assert "gone.igs.mha" in err and "e1:" not in err and not (tmp_path / "no").exists()
    # the same sweeps with --method: the classical estimators take 2 frames, so only the missing file stops it
    data = dataset(tmp_path / "d2", [("e1", "train", sw["e1"]), ("s", "test", sw["short"]),
                                     ("m", "test", tmp_path / "gone.igs.mha")])
    assert evaluate("--method", "linear", "--data", data, "--out", tmp_path / "no") == 2
    err = capsys.readouterr().err
    assert "1 of 2 test sweeps cannot be scored" in err and "gone.igs.mha" in err


# -- F7 and F4: dc2 train --init, and a network's training cases ----------------------------------

@pytest.fixture(scope="module")
def tuned(sw, tmp_path_factory):
    """The bundled DC2-Net fine-tuned for one epoch on e1, e2 (val e3; e4 is a test case)."""
    root = tmp_path_factory.mktemp("ft")
    data = dataset(root / "data", [("e1", "train", sw["e1"]), ("e2", "train", sw["e2"]), ("e3", "val", sw["e3"]),
                                   ("e4", "test", sw["e4"])])
    from dc2core.checkpoint import BUNDLED

    run = root / "run"
    assert main(["train", "--init", str(BUNDLED), "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--progress-format", "none"]) == 0
    return {"data": data, "run": run}


def test_train_init_records_the_base_and_warns_only_outside_both_ranges(sw, tuned):
    from dc2core.checkpoint import BUNDLED, load_motion_model, read_model_meta
    from dc2core.estimators.learned import input_warnings
    from dc2core.io import read_sweep
    from dc2core.preprocess import fit_preprocess
    from dc2core.provenance import file_sha256

    base = read_model_meta(BUNDLED)
    m = load_motion_model(tuned["run"] / "best.safetensors")
    assert not m.config.train.freeze_bn  # fine-tuning recomputes the BatchNorm statistics by default
    init = m.provenance["init"]
    assert init["path"] == str(BUNDLED.resolve()) and init["sha256"] == file_sha256(BUNDLED)
    assert init["provenance"] == base["provenance"] and init["training_data"] == base["training_data"]
    assert [(c["case"], c["split"], c["path"]) for c in m.provenance["cases"]] == [
        ("e1", "train", str(sw["e1"].resolve())), ("e2", "train", str(sw["e2"].resolve())),
        ("e3", "val", str(sw["e3"].resolve()))]  # the test case is not read
    td = m.training_data
    for k in ("spacing_mm", "depth_mm", "field_width_mm", "network_pixel_mm"):
        own, b = td["fine_tuning"][k], base["training_data"][k]
        assert td[k] == [min(own[0], b[0]), max(own[1], b[1])], k
    assert td["n_cases"] == 2
    # a sweep like the base's training data: no warning from the union, one from the fine-tuning's own ranges
    wide = fit_preprocess(read_sweep(sw["wide"]), m.config.preprocess)
    assert input_warnings(m, wide) == []
    m.training_data = td["fine_tuning"]
    assert any("pixel spacing" in w for w in input_warnings(m, wide))


def test_a_resumed_fine_tuning_keeps_its_init(tuned, tmp_path):
    from dc2core.checkpoint import read_model_meta

    run = tmp_path / "run"
    shutil.copytree(tuned["run"], run)
    assert main(["train", "--data", str(tuned["data"]), "--out", str(run), "--resume", "--epochs", "2",
                 "--progress-format", "none"]) == 0
    first, last = read_model_meta(tuned["run"] / "last.safetensors"), read_model_meta(run / "last.safetensors")
    assert last["provenance"]["epochs"] == 2 and last["provenance"]["init"] == first["provenance"]["init"]
    assert last["training_data"] == first["training_data"]


def test_a_resume_takes_the_run_as_it_began(sw, tuned, tmp_path, capsys):
    """--resume continues on the dataset and train / val cases the run began with, and with its own
    options: another --data, a manifest whose splits changed (a trained-on case moved to test would
    then be scored as held out), or an option it would ignore, is refused with one line."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tuned["run"], run)
    capsys.readouterr()
    moved = dataset(tmp_path / "moved", [("e1", "train", sw["e1"]), ("e2", "test", sw["e2"]), ("e3", "val", sw["e3"])])
    for data, words in ((moved, "the run began on the dataset"),):
        assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--epochs", "2",
                     "--progress-format", "none"]) == 2
        assert words in capsys.readouterr().err
    man = tuned["data"] / "manifest.csv"
    before = man.read_text()
    try:
        man.write_text(before.replace("e2,p_e2,train", "e2,p_e2,test"))
        assert main(["train", "--data", str(tuned["data"]), "--out", str(run), "--resume", "--epochs", "2",
                     "--progress-format", "none"]) == 2
        err = capsys.readouterr().err
        assert "train / val cases differ from those the run began with (no longer e2 (train))" in err, err
    finally:
        man.write_text(before)
    assert main(["train", "--data", str(tuned["data"]), "--out", str(run), "--resume", "--epochs", "2", "--lr", "5",
                 "--progress-format", "none"]) == 2
    assert "--lr would change it: train.lr 5.0 (the run: 0.0003)" in capsys.readouterr().err
    assert (run / "last.pt").is_file() and not (run / "metrics.csv").read_text().count("\n2,")  # nothing trained
    from dc2core.checkpoint import BUNDLED  # the run's own command again, with --resume: fine

    assert main(["train", "--init", str(BUNDLED), "--data", str(tuned["data"]), "--out", str(run), "--resume",
                 "--epochs", "2", "--progress-format", "none"]) == 0


def test_a_sweep_in_two_splits_is_refused(sw, tmp_path):
    from dc2core.io.manifest import read_manifest

    data = dataset(tmp_path / "d", [("a", "train", sw["e1"]), ("b", "val", sw["e1"])])
    with pytest.raises(FileFormatError, match=r"cases 'a' \(train\) and 'b' \(val\) are the same file"):
        read_manifest(data)


def test_a_network_is_not_scored_on_its_training_cases(sw, tuned, tmp_path, capsys):
    model, data = tuned["run"] / "best.safetensors", tuned["data"]
    capsys.readouterr()
    assert evaluate("--model", model, "--data", data, "--split", "all", "--out", tmp_path / "no") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "3 of the 4 all cases were seen by the model" in err[0], err
    assert "e1 (train)" in err[0] and "e3 (val)" in err[0] and "--allow-training-data" in err[0]
    assert not (tmp_path / "no").exists()
    assert evaluate("--model", model, "--data", data, "--out", tmp_path / "test") == 0  # its test case is fine
    leak = json.loads((tmp_path / "test" / "summary.json").read_text())["leakage"]
    assert leak["overlap"] == [] and leak["recorded_sweeps"] > 3  # its own cases and the bundled base's
    # the same file under another case name in another dataset is still the same sweep
    other = dataset(tmp_path / "other", [("renamed", "test", sw["e2"]), ("e4", "test", sw["e4"])])
    assert evaluate("--model", model, "--data", other, "--out", tmp_path / "no") == 2
    assert "renamed (train)" in capsys.readouterr().err
    # and a copy of it under another name in another folder (a dataset copied to scratch storage)
    (tmp_path / "scratch").mkdir()
    shutil.copy(sw["e1"], tmp_path / "scratch" / "copy of e1.igs.mha")
    copied = dataset(tmp_path / "copied", [("c1", "test", tmp_path / "scratch" / "copy of e1.igs.mha"),
                                           ("e4", "test", sw["e4"])])
    assert evaluate("--model", model, "--data", copied, "--out", tmp_path / "no") == 2
    err = capsys.readouterr().err
    assert "c1 (train)" in err and "e4" not in err.split("seen by the model")[-1].split("--allow")[0], err
    # a registered estimator is checked through its base
    (tuned["run"] / "reg.json").write_text(json.dumps({"kind": "registered", "base": "best.safetensors"}))
    reg = tuned["run"] / "reg.json"
    assert evaluate("--model", reg, "--data", data, "--split", "val", "--out", tmp_path / "no") == 2
    assert "e3 (val)" in capsys.readouterr().err
    # a checkpoint from before the files were recorded (case names only) is checked by name in its folder
    from dc2core.checkpoint import model_from_state, read_model_file, save_model

    meta, state = read_model_file(model)
    old = {k: v for k, v in meta["provenance"].items() if k not in ("cases", "init")}
    legacy = tmp_path / "legacy.safetensors"
    net = model_from_state(meta, state).net
    from dc2core.config import Config

    save_model(legacy, net, Config.from_dict(meta["config"]), label_scale=meta["label_scale"],
               training_data=meta["training_data"], provenance=old)
    assert evaluate("--model", legacy, "--data", data, "--split", "val", "--out", tmp_path / "no") == 2
    assert "e3 (val)" in capsys.readouterr().err
    assert evaluate("--model", legacy, "--data", data, "--split", "val", "--out", tmp_path / "val",
                    "--allow-training-data") == 0
    summary = json.loads((tmp_path / "val" / "summary.json").read_text())
    assert [(o["case"], o["seen_as"], o["matched_by"]) for o in summary["leakage"]["overlap"]] == [
        ("e3", "val", "the same case name in the same dataset folder")]
    assert summary["leakage"]["allowed"] is True and summary["cases"][0]["seen_in_training"] == "val"
    assert "seen by the model" in capsys.readouterr().err  # scored, and said loudly


def test_a_calibrated_model_and_its_base_are_not_scored_on_their_sweeps(sw, tmp_path, capsys):
    cal1, cal2 = tmp_path / "cal1.json", tmp_path / "cal2.json"
    assert main(["calibrate", str(sw["e1"]), str(sw["e2"]), "--out", str(cal1), "--progress-format", "none"]) == 0
    assert main(["calibrate", str(sw["e3"]), "--base", str(cal1), "--out", str(cal2), "--progress-format", "none"]) == 0
    data = dataset(tmp_path / "data", [("e1", "test", sw["e1"]), ("e4", "test", sw["e4"])])
    capsys.readouterr()
    assert evaluate("--model", cal1, "--data", data, "--out", tmp_path / "no") == 2
    assert "e1 (calibration)" in capsys.readouterr().err
    assert evaluate("--model", cal2, "--data", data, "--out", tmp_path / "no") == 2  # seen by its base
    assert f"its base model {cal1.resolve()}" in capsys.readouterr().err
    assert evaluate("--model", cal2, "--data", data, "--out", tmp_path / "ev", "--allow-training-data") == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert [(o["case"], o["seen_as"], o["matched_by"]) for o in summary["leakage"]["overlap"]] == [
        ("e1", "calibration", "the same file")]
    assert [c.get("seen_in_training") for c in summary["cases"]] == ["calibration", None]
    assert "1 of them seen in training" in capsys.readouterr().out


def test_train_init_with_freeze_bn_in_its_config_keeps_the_bases_statistics(sw, tmp_path):
    from dc2core.checkpoint import BUNDLED, load_motion_model

    data = dataset(tmp_path / "data", [("e1", "train", sw["e1"]), ("e2", "val", sw["e2"])])
    (tmp_path / "c.toml").write_text("[train]\nfreeze_bn = true\n")
    run = tmp_path / "run"
    assert main(["train", "--init", str(BUNDLED), "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--config", str(tmp_path / "c.toml"), "--progress-format", "none"]) == 0
    from dc2core.checkpoint import read_model_file

    assert load_motion_model(run / "last.safetensors").config.train.freeze_bn
    _, base = read_model_file(BUNDLED)
    _, tuned = read_model_file(run / "last.safetensors")
    stats = [k for k in base if k.endswith(("running_mean", "running_var"))]
    assert stats and all(np.array_equal(base[k].numpy(), tuned[k].numpy()) for k in stats)  # the base's, exactly
    assert any(not np.array_equal(base[k].numpy(), tuned[k].numpy()) for k in base if k.endswith("weight"))
