"""dc2 calibrate: a hybrid estimator (or a fine-tuned network) from a few tracked sweeps of one
probe, an ordinary --model file carrying its provenance; bad inputs refused with one line."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.estimators import HybridEstimator, load_estimator

SIZE = ["--height", "112", "--width", "144", "--probe-family", "endocavity", "--progress-format", "none"]


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """Three tracked sweeps of one probe family (PLUS metafiles + the simulator's sidecars)."""
    d = tmp_path_factory.mktemp("cal")
    paths = []
    for seed in (1, 2, 3):
        p = d / f"s{seed}.igs.mha"
        assert main(["simulate", "--out", str(p), "--seed", str(seed), "--frames", "14", *SIZE]) == 0
        paths.append(p)
    short = d / "short.igs.mha"
    assert main(["simulate", "--out", str(short), "--seed", "4", "--frames", "6", *SIZE]) == 0
    other = d / "deeper.igs.mha"
    assert main(["simulate", "--out", str(other), "--seed", "5", "--frames", "14", *SIZE, "--probe", "depth_mm=80"]) == 0
    small = d / "small.igs.mha"
    assert main(["simulate", "--out", str(small), "--seed", "6", "--frames", "14", "--height", "96", "--width", "144",
                 "--probe-family", "endocavity", "--progress-format", "none"]) == 0
    from dc2core.io import read_sweep, write_plus_metafile

    untracked = d / "untracked.igs.mha"
    write_plus_metafile(read_sweep(paths[0]).with_(poses=None, masks=None), untracked)
    return {"ok": paths, "short": short, "deeper": other, "small": small, "untracked": untracked}


def test_calibrate_writes_a_hybrid_model_with_provenance(sweeps, tmp_path, capsys):
    out = tmp_path / "probe.json"
    masks = [p.with_name(p.name.replace(".igs.mha", "_mask.igs.mha")) for p in sweeps["ok"][:2]]
    assert all(m.is_file() for m in masks)  # as `s*.igs.mha` would give them: the masks beside the sweeps
    assert main(["calibrate", *map(str, sorted(sweeps["ok"][:2] + masks)), "--out", str(out),
                 "--progress-format", "none"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "2 sweeps" in printed and "leaving out 2 mask file(s) beside their sweeps" in captured.err
    est = load_estimator(out)
    assert isinstance(est, HybridEstimator) and len(est.curves) == est.n_depths
    prov = json.loads(out.read_text())["provenance"]
    assert prov["n_sweeps"] == 2 and [s["name"] for s in prov["sweeps"]] == ["s1", "s2"]
    # each sweep's tracked tilt lever is recorded, and its range printed with what it means
    from dc2core.geometry import poses_to_params
    from dc2core.io import read_sweep
    from dc2core.metrics import tilt_lever_mm

    levers = [tilt_lever_mm(poses_to_params(read_sweep(p).poses)) for p in sweeps["ok"][:2]]
    np.testing.assert_allclose(prov["tilt_lever_mm"], levers, atol=0.01)
    assert f"tilt lever (how far above the image's origin they pivot) is {min(levers):.0f} to {max(levers):.0f} mm" \
        in printed and "get their tilt misread" in printed
    assert prov["frame_size"] == [112, 144] and prov["calibrated_by"] == "dc2 calibrate"
    from dc2core.io import read_sweep

    s = read_sweep(sweeps["ok"][2])
    np.testing.assert_allclose(prov["pixel_spacing_mm"], s.spacing)
    assert prov["probe"]["family"] == "endocavity" and prov["probe"]["settings"]["center_frequency_mhz"] == 6.5
    # an ordinary --model: it estimates a held-out sweep of the probe
    pred = est.predict(s.with_(poses=None))
    assert pred.params.shape == (13, 6) and pred.std is not None and pred.warnings == ()
    # --overwrite is needed to replace it; a .json base reuses its settings
    assert main(["calibrate", str(sweeps["ok"][0]), "--out", str(out), "--progress-format", "none"]) == 2
    assert main(["calibrate", str(sweeps["ok"][0]), "--base", str(out), "--out", str(out), "--overwrite",
                 "--progress-format", "none"]) == 0
    base_rec = json.loads(out.read_text())["provenance"]["base"]  # the base: resolved path, SHA-256, its provenance
    assert base_rec["path"] == str(out.resolve()) and len(base_rec["sha256"]) == 64
    assert base_rec["provenance"]["calibrated_by"] == "dc2 calibrate" and base_rec["provenance"]["n_sweeps"] == 2
    # a new calibration divides by each sweep's correlation floor; a base without it keeps it off
    assert json.loads(out.read_text())["noise_floor"] is True
    base = json.loads(out.read_text())
    base["noise_floor"] = False
    (tmp_path / "raw.json").write_text(json.dumps(base))
    assert main(["calibrate", str(sweeps["ok"][0]), "--base", str(tmp_path / "raw.json"), "--out",
                 str(tmp_path / "raw2.json"), "--progress-format", "none"]) == 0
    assert json.loads((tmp_path / "raw2.json").read_text())["noise_floor"] is False


def test_calibrated_model_runs_in_reconstruct(sweeps, tmp_path):
    model = tmp_path / "probe.json"
    assert main(["calibrate", *map(str, sweeps["ok"][:2]), "--out", str(model), "--progress-format", "none"]) == 0
    out = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "dc2core", "reconstruct", str(sweeps["ok"][2]), "--model", str(model),
                        "--out", str(out), "--no-segmentation", "--progress-format", "none"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads(next(out.glob("*.json")).read_text()) if list(out.glob("*.json")) else {}
    assert "hybrid" in json.dumps(report)


def test_three_or_more_sweeps_give_a_drift_band_from_a_leave_one_out(sweeps, tmp_path, capsys):
    from dc2core.estimators.classical import training_params
    from dc2core.io import read_sweep
    from dc2core.training.calibrate import hybrid_drift_band, measure_sweeps
    from dc2core.uncertainty import find_drift_model

    out = tmp_path / "probe.json"
    assert main(["calibrate", *map(str, sweeps["ok"]), "--out", str(out), "--progress-format", "none"]) == 0
    assert "drift band from a leave-one-out over the 3 sweeps" in capsys.readouterr().out
    band = find_drift_model(load_estimator(out))
    assert band is not None and band.n_sweeps == 3 and "leave-one-out" in band.calibrated_on
    # the band is the leave-one-out's: each sweep estimated by a hybrid calibrated on the other two
    ss = [read_sweep(p) for p in sweeps["ok"]]
    again = hybrid_drift_band(ss, measured=measure_sweeps(ss))
    np.testing.assert_allclose(band.bias_std, again.bias_std)
    h01 = HybridEstimator().fit(ss[:2])
    pred = h01.predict(ss[2].with_(poses=None)).params
    err = pred - training_params(ss[2])
    # one of the three sweeps' biases: under the maximum-likelihood fit none exceeds sqrt(3) model stds
    assert (np.abs(err.mean(0)) <= np.sqrt(3) * band.sweep_bias_std(pred) + 1e-9).all()
    # fewer than 3 sweeps: no band, and the command says so
    two = tmp_path / "two.json"
    assert main(["calibrate", *map(str, sweeps["ok"][:2]), "--out", str(two), "--progress-format", "none"]) == 0
    assert "no drift band: it needs 3 or more sweeps" in capsys.readouterr().out
    assert find_drift_model(load_estimator(two)) is None


@pytest.mark.parametrize("case, match", [
    ("untracked", "has no tracking"), ("short", "has 6 frames"), ("deeper", "pixel spacing"),
    ("small", "frames are 96 x 144 pixels"),
])
def test_bad_inputs_one_line_nothing_written(sweeps, tmp_path, capsys, case, match):
    out = tmp_path / "m.json"
    assert main(["calibrate", str(sweeps["ok"][0]), str(sweeps[case]), "--out", str(out),
                 "--progress-format", "none"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and str(sweeps[case]) in err[0], err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_bad_options(sweeps, tmp_path, capsys):
    s = str(sweeps["ok"][0])
    assert main(["calibrate", s, "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "must end in .json" in capsys.readouterr().err
    lin = tmp_path / "lin.json"
    lin.write_text(json.dumps({"kind": "linear", "params": [0, 0, 0.1, 0, 0, 0]}))
    assert main(["calibrate", s, "--base", str(lin), "--out", str(tmp_path / "m.json")]) == 2
    assert "must be a hybrid" in capsys.readouterr().err
    assert main(["calibrate", s, "--base", str(tmp_path / "none.json"), "--out", str(tmp_path / "m.json")]) == 2
    assert main(["calibrate", *[s] * 11, "--out", str(tmp_path / "m.json")]) == 2
    assert "1 to 10" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lin.json"]


def test_finetune_a_network(sweeps, tmp_path):
    from dc2core.checkpoint import BUNDLED, load_motion_model

    out = tmp_path / "ft.safetensors"
    assert main(["calibrate", *map(str, sweeps["ok"][:2]), "--base", str(BUNDLED), "--out", str(out), "--epochs", "1",
                 "--progress-format", "none"]) == 0
    m = load_motion_model(out)
    cal = m.provenance["calibration"]
    assert cal["n_sweeps"] == 2 and cal["frame_size"] == [112, 144] and cal["base"]["path"] == str(BUNDLED.resolve())
    assert m.provenance["epochs"] == 1 and len(m.provenance["train_cases"]) == 2
    from dc2core.provenance import file_sha256

    # the base network, as dc2 train --init records it: path, SHA-256, its own provenance and ranges
    init = m.provenance["init"]
    assert init["path"] == str(BUNDLED.resolve()) and init["sha256"] == file_sha256(BUNDLED) == cal["base"]["sha256"]
    assert init["provenance"]["train_cases"] == load_motion_model(BUNDLED).provenance["train_cases"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ft.safetensors"]  # the run folder is gone
    est = load_estimator(out)
    assert est.kind == "learned" and est.predict(load_sweep(sweeps["ok"][2])).params.shape == (13, 6)
    assert not m.config.train.freeze_bn  # by default the statistics are the calibration sweeps' (new probes)


def test_finetuning_with_freeze_bn_keeps_the_bases_batchnorm_statistics(sweeps, tmp_path):
    """With --freeze-bn a fine-tuning whose weights do not move (lr 1e-12) gives the base's estimate:
    the few sweeps' BatchNorm statistics do not replace the base's (without it they do: 26.7 -> 42.2 %
    drift in a red team on sweeps like the base's, with no weight changed)."""
    from dc2core.checkpoint import BUNDLED

    out = tmp_path / "still.safetensors"
    assert main(["calibrate", *map(str, sweeps["ok"][:2]), "--base", str(BUNDLED), "--out", str(out), "--epochs", "1",
                 "--lr", "1e-12", "--freeze-bn", "--progress-format", "none"]) == 0
    s = load_sweep(sweeps["ok"][2])
    np.testing.assert_allclose(load_estimator(out).predict(s).params, load_estimator(BUNDLED).predict(s).params,
                               atol=1e-4)


def load_sweep(p):
    from dc2core.io import read_sweep

    return read_sweep(p).with_(poses=None)


def test_calibrate_takes_a_plus_recording_with_its_calibration(tmp_path):
    """A PLUS user's recording and device set: `dc2 calibrate --calibration` reads the tracking as
    every command does (without it, the ProbeToTracker tracking is refused)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    data = Path(__file__).parent / "data" / "plus"
    mha, xml = data / "NwirePhantomFreehand.igs.mha", data / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"
    run = lambda *a: subprocess.run([sys.executable, "-m", "dc2core", "calibrate", *map(str, a)],  # noqa: E731
                                    capture_output=True, text=True, timeout=600)
    r = run(mha, "--out", tmp_path / "no.json")
    assert r.returncode == 2 and "--calibration" in r.stderr and not (tmp_path / "no.json").exists()
    r = run(mha, "--calibration", xml, "--out", tmp_path / "probe.json")
    assert r.returncode == 0, r.stderr
    prov = json.loads((tmp_path / "probe.json").read_text())["provenance"]
    assert prov["frame_size"] == [616, 820] and prov["n_sweeps"] == 1
    from dc2core.io import read_calibration

    assert prov["pixel_spacing_mm"] == pytest.approx(list(read_calibration(xml).spacing))  # from the calibration
