"""dc2 simulate / simulate-dataset: files written, read back, refusals, resume, patient splits."""
import csv
import json

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.io import read_sweep
from dc2core.simulate.dataset import patient_splits

SMALL = ["--frames", "6", "--height", "48", "--width", "64"]


def test_simulate_writes_files_that_read_back(tmp_path):
    out = tmp_path / "case.igs.mha"
    assert main(["simulate", "--out", str(out), "--seed", "4", *SMALL, "--progress-format", "none"]) == 0
    side = json.loads((tmp_path / "case.json").read_text())
    assert side["seed"] == 4 and 15 <= side["prostate_cc"] <= 80 and "probe" in side
    sw = read_sweep(out)
    assert sw.frames.shape == (6, 48, 64) and sw.poses is not None and sw.masks is not None
    np.testing.assert_allclose(sw.spacing, side["spacing_mm"], rtol=1e-6)
    # the files hold exactly what the library makes for that seed (frames, masks, frame_to_world)
    from dc2core.simulate import ProbeConfig, simulate_sweep

    ref = simulate_sweep(4, n_frames=6, height=48, width=64)
    np.testing.assert_array_equal(sw.frames, ref.frames)
    np.testing.assert_array_equal(sw.masks, ref.masks)
    np.testing.assert_allclose(sw.poses, ref.poses, atol=1e-4)
    assert isinstance(ProbeConfig(**side["probe"]), ProbeConfig)


def test_simulate_refuses_existing_output(tmp_path, capsys):
    out = tmp_path / "case.igs.mha"
    assert main(["simulate", "--out", str(out), *SMALL, "--progress-format", "none"]) == 0
    before = out.read_bytes()
    assert main(["simulate", "--out", str(out), "--seed", "9", *SMALL, "--progress-format", "none"]) == 2
    assert "exists" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(["simulate", "--out", str(out), "--seed", "9", *SMALL, "--overwrite", "--progress-format", "none"]) == 0
    assert out.read_bytes() != before


@pytest.mark.parametrize("extra", [
    ["--frames", "-3"], ["--probe", "fan_angle_deg=200"], ["--probe", "depth_mm=0"], ["--probe", "nonsense"],
    ["--probe", "radius_mm=abc"], ["--height", "4"],
])
def test_simulate_bad_input_writes_nothing(tmp_path, extra, capsys):
    out = tmp_path / "bad.igs.mha"
    args = ["simulate", "--out", str(out), *SMALL, *extra, "--progress-format", "none"]
    assert main(args) == 2
    assert "error" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_dataset_manifest_splits_by_patient_and_resumes(tmp_path):
    out = tmp_path / "ds"
    args = ["simulate-dataset", "--out", str(out), "--patients", "3", "--sweeps-per-patient", "2", "--seed", "1",
            "--workers", "1", "--frames", "4", "6", "--height", "32", "--width", "40", "--progress-format", "none"]
    assert main(args) == 0
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert len(rows) == 6 and set(rows[0]) == {"case", "patient", "split", "path", "mask_path", "frames", "prostate_cc"}
    by_patient = {}
    for r in rows:
        by_patient.setdefault(r["patient"], set()).add(r["split"])
        assert (out / r["path"]).exists() and (out / r["mask_path"]).exists()
        assert 4 <= int(r["frames"]) <= 6
    assert all(len(s) == 1 for s in by_patient.values())
    assert {next(iter(s)) for s in by_patient.values()} == {"train", "val", "test"}
    # resume: a removed case is redone, the others are kept untouched
    keep = out / rows[0]["path"]
    mtime = keep.stat().st_mtime_ns
    (out / f"{rows[1]['case']}.json").unlink()
    assert main(args) == 0
    assert keep.stat().st_mtime_ns == mtime
    assert (out / f"{rows[1]['case']}.json").exists()
    # other parameters in the same folder are refused
    assert main([*args[:-2], "--seed", "2", "--progress-format", "none"]) == 2


def test_patient_splits_deterministic_and_proportional():
    s = patient_splits(100, 7)
    assert s == patient_splits(100, 7)
    assert (s.count("train"), s.count("val"), s.count("test")) == (70, 15, 15)


def test_one_probe_dataset_fixes_the_hardware_and_varies_the_settings(tmp_path):
    from dc2core.simulate.probe import HARDWARE_SETTINGS, ProbeConfig

    out = tmp_path / "ds"
    args = ["simulate-dataset", "--out", str(out), "--patients", "3", "--seed", "5", "--workers", "1",
            "--frames", "3", "--height", "32", "--width", "40", "--one-probe", "--probe", "elevation_focus_mm=30",
            "--progress-format", "none"]
    assert main(args) == 0
    probes = [json.loads(p.read_text())["probe"] for p in sorted(out.glob("p*_s00.json"))]
    assert len(probes) == 3
    default = ProbeConfig()
    for k in HARDWARE_SETTINGS:
        want = 30.0 if k == "elevation_focus_mm" else getattr(default, k)
        assert {p[k] for p in probes} == {want}, k
    for k in ("center_frequency_mhz", "depth_mm", "gain_db"):
        assert len({p[k] for p in probes}) == 3, k
    assert json.loads((out / "dataset.json").read_text())["probe_overrides"]["radius_mm"] == default.radius_mm
