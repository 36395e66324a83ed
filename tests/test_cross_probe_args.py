"""Helpers of the benchmarks: which calibration counts the speckle-net is calibrated on, what a
test sweep's drift is made of (benchmarks/cross_probe.py), where benchmarks.uncertainty keeps a
model's evaluations."""
import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cross_probe import speckle_counts


def test_speckle_counts_keep_one_and_the_calibration_set_and_drop_impossible_ones():
    assert speckle_counts(argparse.Namespace(calibration=10, counts=[4, 0, 12, 4])) == [1, 4, 10]
    assert speckle_counts(argparse.Namespace(calibration=4, counts=[])) == [1, 4]
    assert speckle_counts(argparse.Namespace(calibration=1, counts=[4])) == [1]


def test_benchmark_uncertainty_keeps_each_models_evaluations_apart(tmp_path):
    """Two --model runs on one --work share the simulated sweeps, never an evaluation or a band."""
    from benchmarks.uncertainty import model_work

    a = model_work(tmp_path, Path("dc2core/weights/dc2net_small_registered.json"))
    b = model_work(tmp_path, Path("dc2core/weights/dc2net_small.safetensors"))
    assert a != b and a.parent == b.parent == tmp_path / "by-model"


def _fan(lever_mm, n=60, deg=0.5):
    """Per-gap motion of a tilt about an axis ``lever_mm`` above the image origin (small angles)."""
    p = np.zeros((n, 6))
    p[:, 3] = deg * np.where(np.arange(n) < n // 2, 1.0, -0.6) * (1 + 0.3 * np.sin(np.arange(n)))
    p[:, 2] = np.radians(p[:, 3]) * lever_mm
    return p


def test_sweep_anatomy_reads_the_lever_the_tilt_error_and_the_pivot(tmp_path):
    from benchmarks.cross_probe import drift_anatomy, sweep_anatomy

    (tmp_path / "a.json").write_text(json.dumps({"sweep": {"pivot_mm": 33.0}}))
    true, est = _fan(15.0), _fan(47.0)
    est[:, 3] *= 1.1
    rec = sweep_anatomy(tmp_path / "a.igs.mha", true, est, (200, 300), (0.2, 0.2))
    assert rec["lever_mm_true"] == pytest.approx(15.0, rel=1e-6)
    assert rec["lever_mm_estimated"] == pytest.approx(47.0 / 1.1, rel=1e-6)
    assert rec["tilt_error_relative"] == pytest.approx(0.1 * true[:, 3].sum() / np.abs(true[:, 3]).sum())
    assert rec["pivot_mm"] == 33.0 and len(rec["final_drift_vector_mm"]) == 3
    assert sweep_anatomy(tmp_path / "b.igs.mha", true, true, (200, 300), (0.2, 0.2))["pivot_mm"] is None
    recs = [{"family": "f", **sweep_anatomy(tmp_path / "a.igs.mha", _fan(l), _fan(40.0), (200, 300), (0.2, 0.2))}
            for l in (10.0, 20.0, 30.0, 50.0)]
    lines = drift_anatomy(recs, 4)
    assert len(lines) == 3 and lines[2].startswith("| f | 4 | ")


def test_the_uncalibrated_benchmark_uses_the_other_benchmarks_sweeps_and_checks_its_sets(tmp_path):
    """Its default sets are the speckle-net benchmark's unseen seeds and the cross-probe test sets
    (the same seeds, so a --set pointing at their folders reuses the same sweeps); a bad --set is
    refused before anything runs; benchmarks.uncertainty refuses to mix frame geometries in a work folder."""
    from benchmarks.cross_probe import SEED
    from benchmarks.speckle_net import TEST_SET
    from benchmarks.uncalibrated import main, recipes
    from benchmarks.uncertainty import GEOMETRY, check_geometry, geometry_args

    r = recipes(8)
    assert r["unseen seeds"][0] == TEST_SET[0] and str(TEST_SET[2]) in map(str, r["unseen seeds"][1])
    assert r["endocavity"][1][3] == SEED + 1 and r["abdominal"][1][3] == SEED + 11
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x.md"), "--set", "nolabel"])
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x.md"), "--set", f"a={tmp_path}"])  # no manifest.csv there
    assert not (tmp_path / "x.md").exists()
    big = geometry_args([80, 130], 480, 640)
    assert geometry_args() == GEOMETRY and big[-3:] == ["480", "--width", "640"]
    check_geometry(tmp_path, big)
    check_geometry(tmp_path, big)  # the same again: fine
    with pytest.raises(SystemExit, match="another --work"):
        check_geometry(tmp_path, GEOMETRY)


def test_the_band_benchmark_calibrates_on_one_probe_without_installing_it(tmp_path, capsys):
    """`--calibrate-on one-probe` fits the band on other patients of the one-probe set's probe (its
    own seed, the same hardware flag) and refuses --install before simulating anything: the bundled
    band must stay the generator's."""
    from benchmarks.uncertainty import CALIBRATION_SETS, SETS, main

    name = CALIBRATION_SETS["one-probe"]
    assert SETS[name][1] == SETS["one-probe"][1] == ["--one-probe"]
    assert len({seed for seed, _ in SETS.values()}) == len(SETS)  # every set its own patients
    assert CALIBRATION_SETS["generator"] == "calibration"
    with pytest.raises(SystemExit):
        main(["--work", str(tmp_path / "w"), "--calibrate-on", "one-probe", "--install"])
    assert "--install installs the generator's band only" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
