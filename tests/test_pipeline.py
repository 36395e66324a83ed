"""End to end: dc2core.reconstruct (dc2core/pipeline.py) and `dc2 reconstruct` / `dc2 batch` on small simulated
sweeps, with a tiny *untrained* model saved by the real checkpoint code. These tests check
the pipeline (files, geometry, report, refusals), not accuracy: accuracy is measured in
docs/results.md with the bundled model."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from dc2core import geometry as g
from dc2core.io import read_sweep, write_plus_metafile
from dc2core.pipeline import reconstruct
from dc2core.simulate import simulate_sweep


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tinymodel import save_tiny_model

    return save_tiny_model(tmp_path_factory.mktemp("model") / "tiny.safetensors", [0.1, 0.1, 0.2, 0.2, 0.1, 0.1])


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    s = simulate_sweep(5, n_frames=16, height=96, width=128)
    path = tmp_path_factory.mktemp("in") / "case.igs.mha"
    write_plus_metafile(s, path, write_masks=True)
    return path


def test_reconstruct_writes_consistent_outputs(tiny_model, sweep_file, tmp_path):
    out = tmp_path / "rec"
    rec = reconstruct(sweep_file, model=tiny_model, out_dir=out, anchor="first-pose")
    for f in ["volume.nii.gz", "segmentation.nii.gz", "trajectory.csv", "trajectory.igs.mha", "report.json"]:
        assert (out / f).is_file(), f
    assert not list(tmp_path.glob(".rec.partial-*"))
    vol = sitk.ReadImage(str(out / "volume.nii.gz"))
    seg = sitk.ReadImage(str(out / "segmentation.nii.gz"))
    assert vol.GetSize() == seg.GetSize()
    np.testing.assert_allclose(vol.GetOrigin(), seg.GetOrigin(), atol=1e-5)
    np.testing.assert_allclose(vol.GetDirection(), seg.GetDirection(), atol=1e-6)
    np.testing.assert_allclose(vol.GetOrigin(), rec.volume.grid.origin, atol=1e-4)
    assert seg.GetPixelID() == sitk.sitkUInt8
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == 16 and report["segmentation"]["source"] == "given"
    assert report["prostate_volume_cc"] > 0
    m = report["metrics_vs_tracking"]
    for key in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "drift_rate_percent", "dice"):
        assert np.isfinite(m[key])
    # anchored at the first tracked pose: frame 0 is exact.
    truth = read_sweep(sweep_file).poses
    np.testing.assert_allclose(rec.poses[0], truth[0], atol=1e-9)
    # the trajectory written twice agrees with the estimate
    csv = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)[:, 1:].reshape(-1, 4, 4)
    np.testing.assert_allclose(csv, rec.poses, atol=1e-6)
    back = read_sweep(out / "trajectory.igs.mha", masks=None)
    np.testing.assert_allclose(back.poses, rec.poses, atol=1e-5)
    # motion is consistent with the poses
    np.testing.assert_allclose(g.poses_to_params(rec.poses), rec.motion, atol=1e-6)


def test_reconstruct_ignores_the_input_tracking(tiny_model, sweep_file):
    s = read_sweep(sweep_file)
    a = reconstruct(s, model=tiny_model, segmentation="none")
    b = reconstruct(s.with_(poses=None), model=tiny_model, segmentation="none")
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-12)
    assert "metrics_vs_tracking" in a.report and "metrics_vs_tracking" not in b.report


def test_reconstruct_refuses_existing_output_and_bad_args(tiny_model, sweep_file, tmp_path):
    from dc2core.errors import DC2Error, OutputExistsError

    out = tmp_path / "r"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    with pytest.raises(OutputExistsError):
        reconstruct(sweep_file, model=tiny_model, out_dir=out)
    assert (out / "keep.txt").read_text() == "user data"
    with pytest.raises(DC2Error, match="anchor"):
        reconstruct(sweep_file, model=tiny_model, anchor="nowhere")
    s = read_sweep(sweep_file)
    with pytest.raises(DC2Error, match="at least 4 frames|fewer"):
        reconstruct(s.subset(slice(0, 3)), model=tiny_model)


def run_dc2(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dc2core", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_cli_reconstruct_subprocess_and_bad_model(tiny_model, sweep_file, tmp_path):
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o", "--model", tiny_model, "--format", "nrrd")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o" / "volume.nrrd").is_file() and (tmp_path / "o" / "segmentation.nrrd").is_file()
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 16
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 100)
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o2", "--model", bad)
    assert r.returncode == 2 and "Traceback" not in r.stderr and str(bad) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o2").exists()


def test_cli_batch_isolates_bad_cases_and_resumes(tiny_model, sweep_file, tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    s = read_sweep(sweep_file)
    write_plus_metafile(s, src / "good.igs.mha", write_masks=True)
    (src / "broken.igs.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 9 9 9\n")
    out = tmp_path / "out"
    r = run_dc2("batch", "in", "--out", "out", "--model", tiny_model, "--no-segmentation", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    rows = {row.split(",")[0]: row for row in (out / "manifest.csv").read_text().splitlines()[1:]}
    assert ",ok," in rows["good"] and ",failed," in rows["broken"]
    assert (out / "good" / "volume.nii.gz").is_file() and not (out / "broken").exists()
    import csv

    with open(out / "manifest.csv", newline="") as f:
        listed = {r["case"]: r for r in csv.DictReader(f)}
    good = listed["good"]
    # run from tmp_path with relative paths, the manifest still says where everything is from anywhere
    assert Path(good["input"]).is_absolute() and Path(good["out_dir"]).is_absolute()
    assert Path(good["input"]).resolve() == (src / "good.igs.mha").resolve()
    assert Path(good["out_dir"]).resolve() == (out / "good").resolve()
    assert (Path(good["out_dir"]) / good["volume"]).is_file()
    assert Path(listed["broken"]["input"]).resolve() == (src / "broken.igs.mha").resolve()
    angle = json.loads((out / "good" / "report.json").read_text())["sweep_angle_deg"]
    assert float(good["sweep_angle_deg"]) == pytest.approx(angle, abs=0.01)
    stamp = (out / "good" / "report.json").stat().st_mtime_ns
    r = run_dc2("batch", src, "--out", out, "--model", tiny_model, "--no-segmentation")
    assert r.returncode == 1 and "1 already done" in r.stdout
    assert (out / "good" / "report.json").stat().st_mtime_ns == stamp


def test_batch_resumed_from_another_folder_skips_what_it_did(tiny_model, sweep_file, tmp_path):
    """A manifest with relative paths and a relative --model, run from one folder and resumed from
    another: the same files, so the cases are done (the options' hash was of the paths as spelled)."""
    import shutil

    data = tmp_path / "data"
    data.mkdir()
    s = read_sweep(sweep_file)
    write_plus_metafile(s.with_(masks=None), data / "a.igs.mha")
    write_plus_metafile(s.with_(frames=s.masks, poses=s.poses, masks=None), data / "a_seg.igs.mha")
    (data / "cases.csv").write_text("case,path,mask_path\nA,a.igs.mha,a_seg.igs.mha\n")
    shutil.copy(tiny_model, tmp_path / "tiny.safetensors")
    (tmp_path / "sub").mkdir()
    r = run_dc2("batch", "data/cases.csv", "--out", "out", "--model", "tiny.safetensors", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_dc2("batch", "../data/cases.csv", "--out", "../out", "--model", "../tiny.safetensors", cwd=tmp_path / "sub")
    assert r.returncode == 0 and "1 already done" in r.stdout and "redone" not in r.stderr, r.stdout + r.stderr


def test_batch_redoes_a_case_whose_input_or_options_changed(tiny_model, sweep_file, tmp_path):
    """A finished case records what made it (batch_case.json): a rerun after its input file was
    replaced, or with other options, redoes it instead of reporting the old output as ok; a second
    batch into the same OUT while one runs is refused; an input that now fails is failed, not ok."""
    import csv
    import fcntl

    from dc2core.simulate import simulate_sweep

    src = tmp_path / "in"
    src.mkdir()
    write_plus_metafile(read_sweep(sweep_file), src / "a.igs.mha")
    out = tmp_path / "out"
    args = ["batch", src, "--out", out, "--model", tiny_model, "--no-segmentation"]
    assert run_dc2(*args).returncode == 0
    rec = json.loads((out / "a" / "batch_case.json").read_text())
    assert rec["input"] == str((src / "a.igs.mha").resolve()) and rec["input_signature"].count(":") == 1
    first = (out / "a" / "report.json").stat().st_mtime_ns
    r = run_dc2(*args)
    assert r.returncode == 0 and "1 already done" in r.stdout and (out / "a" / "report.json").stat().st_mtime_ns == first
    write_plus_metafile(simulate_sweep(11, n_frames=14, height=48, width=64), src / "a.igs.mha", overwrite=True)
    r = run_dc2(*args)
    assert r.returncode == 0 and "a: its input or options changed since its output was written: redone" in r.stderr
    assert json.loads((out / "a" / "report.json").read_text())["frames"] == 14
    r = run_dc2(*args, "--voxel-size", "1.5")
    assert "redone" in r.stderr and json.loads((out / "a" / "report.json").read_text())["volume"]["spacing_mm"] == \
        [1.5, 1.5, 1.5]
    (src / "a.igs.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 9 9 9\n")  # now broken
    for _ in range(2):  # the old folder stays, but is not the input's any more: failed on every run
        assert run_dc2(*args, "--voxel-size", "1.5").returncode == 1
        with open(out / "manifest.csv", newline="") as f:
            assert [r["status"] for r in csv.DictReader(f)] == ["failed"]
    with open(out / ".dc2-batch.lock", "a+") as held:  # another batch is writing to OUT
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        r = run_dc2(*args)
    assert r.returncode == 2 and "another dc2 batch is writing to this folder" in r.stderr


def _batch_with_two_workers(tiny_model, sweep_file, tmp_path, n=4):
    """A `dc2 batch --workers 2` process over n cases, once both its workers run: (process, worker pids, OUT)."""
    import os
    import time

    src = tmp_path / "in"
    src.mkdir()
    s = read_sweep(sweep_file)
    for k in range(n):
        write_plus_metafile(s, src / f"c{k}.igs.mha")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-m", "dc2core", "batch", str(src), "--out", str(out), "--model",
                             str(tiny_model), "--no-segmentation", "--workers", "2", "--progress-format", "none"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 120
    while time.monotonic() < end and proc.poll() is None:
        kids = [int(x) for x in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
        workers = [k for k in kids if "spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="ignore")]
        if len(workers) == 2:
            return proc, workers, out
        time.sleep(0.02)
    raise AssertionError(f"no two workers seen: {proc.communicate(timeout=60)}")


def test_batch_survives_a_killed_worker(tiny_model, sweep_file, tmp_path):
    """--workers 2 and one worker killed (as the out-of-memory killer does): its case fails with a
    line saying so and the batch ends, with a manifest, instead of waiting forever."""
    import csv
    import os
    import signal

    proc, workers, out = _batch_with_two_workers(tiny_model, sweep_file, tmp_path)
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 1, err
    with open(out / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and any("a worker process died" in r["error"] for r in rows), rows


def test_batch_stopped_by_sigterm_stops_its_workers_and_leaves_a_manifest(tiny_model, sweep_file, tmp_path):
    """A supervisor's SIGTERM to the batch alone: exit 143, its workers end with it (they used to live
    on), the manifest lists every case (pending where not done), and a rerun finishes them."""
    import csv
    import signal
    import time

    proc, workers, out = _batch_with_two_workers(tiny_model, sweep_file, tmp_path, n=8)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    assert proc.returncode == 143
    def alive(pid):
        try:
            return "spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="ignore")
        except OSError:
            return False

    end = time.monotonic() + 20
    while any(alive(w) for w in workers) and time.monotonic() < end:
        time.sleep(0.05)
    assert time.monotonic() < end, "the workers outlived the batch"
    with open(out / "manifest.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 8
    r = run_dc2("batch", out.parent / "in", "--out", out, "--model", tiny_model, "--no-segmentation")
    assert r.returncode == 0, r.stderr
    with open(out / "manifest.csv", newline="") as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["ok"] * 8


def test_segmentation_metrics_on_a_grid_holding_both_trajectories(sweep_file):
    from dc2core.evaluation import evaluate_sweep

    s = read_sweep(sweep_file)
    # A perfect estimate: Dice 1, no volume error.
    m = evaluate_sweep(s, g.poses_to_params(s.poses))
    assert m["dice"] == pytest.approx(1.0) and m["volume_error_cc"] == pytest.approx(0.0, abs=1e-9)
    assert m["final_drift_mm"] == pytest.approx(0.0, abs=1e-6)
    # An estimate shifted 200 mm away along x after the first frame: only frame 0 (kept at the
    # truth by the re-anchoring) still overlaps, and the comparison still happens on one grid
    # (a low Dice and the true volume, not an empty reference).
    far = s.poses.copy()
    far[1:, 0, 3] += 200.0
    m = evaluate_sweep(s, g.poses_to_params(far), voxel_mm=2.0)
    assert m["volume_true_cc"] > 0 and m["dice"] < 0.5 and m["segmentation_grid_mm"] == 2.0


def test_the_report_and_dc2_evaluate_measure_alike(tiny_model, sweep_file, tmp_path):
    """One evaluation: the report's metrics are dc2 evaluate's for the same sweep and motion."""
    from dc2core.cli import main
    from dc2core.evaluation import evaluate_sweep

    rec = reconstruct(sweep_file, model=tiny_model, segmentation="given")
    report = rec.report["metrics_vs_tracking"]
    direct = evaluate_sweep(read_sweep(sweep_file), rec.motion)
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.csv").write_text(f"case,patient,split,path,mask_path\ncase,p0,test,{sweep_file},\n")
    assert main(["evaluate", "--model", str(tiny_model), "--data", str(data), "--out", str(tmp_path / "ev"),
                 "--no-plots", "--progress-format", "none"]) == 0
    row = json.loads((tmp_path / "ev" / "cases.json").read_text())[0]
    for key in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "drift_rate_percent", "gpe_mm",
                "corr_tz", "dice", "volume_error_cc"):
        assert report[key] == pytest.approx(direct[key], rel=1e-9, abs=1e-12), key
        assert row[key] == pytest.approx(direct[key], rel=1e-9, abs=1e-12), key


def test_public_api_names_the_function_every_time(tiny_model, sweep_file):
    """`dc2core.reconstruct` stays the function after use and whatever is imported first."""
    import dc2core

    for _ in range(2):
        rec = dc2core.reconstruct(sweep_file, model=tiny_model, segmentation="none")
        assert rec.poses.shape == (16, 4, 4)
    from dc2core import reconstruct as fn

    assert callable(fn) and fn is dc2core.pipeline.reconstruct
    for first in ("import dc2core.pipeline, dc2core", "import dc2core, dc2core.pipeline",
                  "import dc2core.cli.reconstruct, dc2core", "from dc2core import reconstruct; import dc2core"):
        code = (f"{first}\nimport dc2core\nassert callable(dc2core.reconstruct), dc2core.reconstruct\n"
                "assert dc2core.reconstruct is dc2core.pipeline.reconstruct\nprint('ok')")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.strip() == "ok", (first, r.stderr)


def test_a_classical_estimator_file_is_a_model(sweep_file, tmp_path):
    from dc2core.estimators import LinearMotion

    s = read_sweep(sweep_file)
    est = LinearMotion()
    est.fit([s])
    path = est.save(tmp_path / "linear.json")
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o", "--model", path, "--no-segmentation")
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["motion_estimator"]["kind"] == "linear"
    np.testing.assert_allclose(np.loadtxt(tmp_path / "o" / "trajectory.csv", delimiter=",", skiprows=1)[:, 1:]
                               .reshape(-1, 4, 4), g.integrate(np.tile(est.params, (15, 1))), atol=1e-6)


def test_a_calibrated_estimator_reports_its_drift_band_and_trust(sweep_file, tmp_path):
    """An estimator file with a drift model: report.json's uncertainty, trajectory.csv's two std
    columns, and the trust verdict on stderr and in the report."""
    from dc2core.estimators import LinearMotion
    from dc2core.uncertainty import DriftModel

    s = read_sweep(sweep_file)
    est = LinearMotion()
    est.fit([s])
    path = est.save(tmp_path / "linear.json")
    d = json.loads(path.read_text())
    d["uncertainty"] = DriftModel(bias_std=[0.05] * 6, noise_std=[0.02] * 6, n_sweeps=20,
                                  calibrated_on="test").to_dict()
    path.write_text(json.dumps(d))
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o", "--model", path, "--no-segmentation")
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    u = rep["uncertainty"]
    assert u["final_drift_mm_p90"] > u["final_drift_mm_p50"] > 0 and u["calibration_sweeps"] == 20
    lo, hi = u["sweep_length_mm_interval"]
    assert lo < rep["sweep_length_mm"] < hi
    csv = np.loadtxt(tmp_path / "o" / "trajectory.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "o" / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert csv.shape == (16, 19) and header[17:] == ["centre_std_mm", "corner_std_mm"]
    assert csv[0, 17] == 0 and (np.diff(csv[:, 17]) >= 0).all()  # the spread grows along the sweep
    assert rep["trust"]["verdict"] in ("ok", "doubtful")
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["trust"] == rep["trust"]["verdict"] and summary["final_drift_mm_p90"] > 0
    from dc2core.report import sweep_angle_deg  # the whole tilt of the trajectory written

    assert rep["sweep_angle_deg"] == pytest.approx(sweep_angle_deg(csv[:, 1:17].reshape(-1, 4, 4)), abs=1e-4)
    assert rep["sweep_angle_deg"] > 0 and summary["sweep_angle_deg"] == pytest.approx(rep["sweep_angle_deg"], abs=0.05)
    if rep["trust"]["verdict"] == "doubtful":
        assert "dc2: trust: doubtful: " in r.stderr


def test_a_blend_reconstructs_and_reports_the_band_of_the_members_it_used(sweep_file, tmp_path):
    """dc2 reconstruct --model BLEND.json: a linear member with a band, and the bundled speckle-net
    as the optional member, which this sweep's coarse pixels (about 0.7 mm) leave out."""
    from dc2core.estimators import LinearMotion
    from dc2core.uncertainty import DriftModel

    s = read_sweep(sweep_file)
    est = LinearMotion()
    est.fit([s])
    d = est.to_dict()
    d["uncertainty"] = DriftModel(bias_std=[0.05] * 6, noise_std=[0.02] * 6, n_sweeps=20, calibrated_on="test").to_dict()
    (tmp_path / "linear.json").write_text(json.dumps(d))
    speckle = Path(__file__).resolve().parents[1] / "dc2core" / "weights" / "speckle_net.json"
    (tmp_path / "blend.json").write_text(json.dumps({"kind": "blend", "members": [
        {"path": "linear.json", "weight": 0.5}, {"path": str(speckle), "weight": 0.5, "optional": True}]}))
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o", "--model", tmp_path / "blend.json",
                "--no-segmentation")
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["motion_estimator"]["kind"] == "blend"
    assert [m["kind"] for m in rep["motion_estimator"]["members"]] == ["linear", "speckle-net"]
    assert any("left out" in w for w in rep["warnings"])
    assert rep["uncertainty"] is not None and rep["uncertainty"]["calibration_sweeps"] == 20
    np.testing.assert_allclose(np.loadtxt(tmp_path / "o" / "trajectory.csv", delimiter=",", skiprows=1)[:, 1:17]
                               .reshape(-1, 4, 4), g.integrate(np.tile(est.params, (15, 1))), atol=1e-6)


def test_a_band_calibrated_on_another_pixel_size_is_a_trust_reason(sweep_file, tmp_path):
    from dc2core.estimators import LinearMotion
    from dc2core.uncertainty import DriftModel

    s = read_sweep(sweep_file)
    est = LinearMotion()
    est.fit([s])
    for rng, note in (([0.05, 0.06], True), ([float(min(s.spacing)), float(max(s.spacing))], False)):
        est.uncertainty = DriftModel(bias_std=[0.05] * 6, noise_std=[0.02] * 6, n_sweeps=20,
                                     extra={"pixel_spacing_mm_range": rng})
        rep = reconstruct(s, model=est, segmentation="none").report
        assert (rep["uncertainty"]["geometry_note"] is not None) == note
        assert any("the band may not hold" in r for r in rep["trust"]["reasons"]) == note


def test_no_drift_band_is_a_trust_reason(tiny_model, sweep_file, tmp_path):
    rec = reconstruct(sweep_file, model=tiny_model, segmentation="none")
    assert rec.report["uncertainty"] is None and rec.uncertainty is None
    assert rec.report["trust"]["verdict"] == "doubtful"
    assert any("no calibrated drift band" in x for x in rec.report["trust"]["reasons"])


def test_error_after_the_images_started_leaves_no_output(tiny_model, sweep_file, tmp_path):
    """The images are written while the report is completed (dc2core.report.OutputWriter): an error
    then (here a corrupt drift band beside the model, read after the volume exists) removes the
    staging folder, and nothing appears under the output name."""
    import shutil

    from dc2core.errors import FileFormatError

    model = tmp_path / "m.safetensors"
    shutil.copy(tiny_model, model)
    (tmp_path / "m.uncertainty.json").write_text("{not json")
    with pytest.raises(FileFormatError, match=r"m\.uncertainty\.json"):
        reconstruct(sweep_file, model=model, out_dir=tmp_path / "rec")
    assert not (tmp_path / "rec").exists()
    assert not list(tmp_path.glob(".rec.partial-*"))


def test_a_known_sweep_angle_scales_the_estimated_tilt(sweep_file, tmp_path):
    """--sweep-angle: an estimate whose tilt is half the truth, given the true angle, ends at the
    true angle and nearer the tracking; the report says what was done; bad angles are refused."""
    from dc2core.estimators import LinearMotion
    from dc2core.report import sweep_angle_deg

    s = read_sweep(sweep_file)
    true_angle = sweep_angle_deg(s.poses)
    est = LinearMotion()
    est.fit([s])
    est.params = np.asarray(est.params, float) * np.array([1, 1, 1, 0.5, 1, 1])  # the tilt read at half
    path = est.save(tmp_path / "half.json")
    plain = reconstruct(s, model=str(path), segmentation="none").report
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "o", "--model", path, "--no-segmentation",
                "--sweep-angle", f"{true_angle:.4f}")
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["sweep_angle_deg"] == pytest.approx(true_angle, abs=0.01)
    assert plain["sweep_angle_deg"] < 0.75 * true_angle
    given = rep["sweep_angle_given"]
    assert given["deg"] == pytest.approx(true_angle, abs=1e-3) and given["tilt_scale"] > 1.5
    assert given["estimated_deg"] == pytest.approx(plain["sweep_angle_deg"], abs=0.01)
    assert any("scales the estimated tilt by" in w for w in rep["warnings"])
    assert rep["trust"]["verdict"] == "doubtful" and any("disagree" in x for x in rep["trust"]["reasons"])
    assert rep["metrics_vs_tracking"]["final_drift_mm"] < plain["metrics_vs_tracking"]["final_drift_mm"]
    csv = np.loadtxt(tmp_path / "o" / "trajectory.csv", delimiter=",", skiprows=1)[:, 1:17].reshape(-1, 4, 4)
    assert sweep_angle_deg(csv) == pytest.approx(true_angle, abs=0.01)  # the trajectory written turns by it
    # refused: a negative angle (argparse), an angle no scale of the tilt reaches, a sweep without tilt
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "bad", "--model", path, "--sweep-angle", "-3")
    assert r.returncode == 2 and "--sweep-angle" in r.stderr and not (tmp_path / "bad").exists()
    r = run_dc2("reconstruct", sweep_file, "--out", tmp_path / "bad", "--model", path, "--sweep-angle", "200")
    assert r.returncode != 0 and "sweep angle must be in [0, 180)" in r.stderr and not (tmp_path / "bad").exists()
    flat = LinearMotion()
    flat.fit([s])
    flat.params = np.asarray(flat.params, float) * np.array([1, 1, 1, 0, 0, 0])
    with pytest.raises(Exception, match="no tilt to scale"):
        reconstruct(s, model=flat, segmentation="none", sweep_angle_deg=10.0)
    from dc2core.pipeline import compound_sweep

    with pytest.raises(Exception, match="for a sensorless reconstruction"):  # a tracked sweep has its own angle
        compound_sweep(s, sweep_angle_deg=10.0, out_dir=tmp_path / "tracked")
    assert not (tmp_path / "tracked").exists()


def test_batch_takes_each_sweeps_angle_from_its_manifest(sweep_file, tmp_path):
    from dc2core.batch import list_cases
    from dc2core.errors import DC2Error

    from dc2core.estimators import LinearMotion

    man = tmp_path / "cases.csv"
    man.write_text(f"path,sweep_angle_deg\n{sweep_file},12.5\n{sweep_file.parent / 'other.igs.mha'},\n")
    cases = list_cases(man)
    assert [c["sweep_angle_deg"] for c in cases] == [12.5, None]
    est = LinearMotion()
    est.fit([read_sweep(sweep_file)])
    model = est.save(tmp_path / "linear.json")
    man.write_text(f"case,path,sweep_angle_deg\nangled,{sweep_file},12.5\nplain,{sweep_file},\n")
    r = run_dc2("batch", man, "--out", tmp_path / "out", "--model", model, "--no-segmentation")
    assert r.returncode == 0, r.stderr
    angled = json.loads((tmp_path / "out" / "angled" / "report.json").read_text())
    plain = json.loads((tmp_path / "out" / "plain" / "report.json").read_text())
    assert angled["sweep_angle_deg"] == pytest.approx(12.5, abs=0.01) and angled["sweep_angle_given"]["deg"] == 12.5
    assert "sweep_angle_given" not in plain and plain["sweep_angle_deg"] != pytest.approx(12.5, abs=0.5)
    man.write_text(f"path,sweep_angle_deg\n{sweep_file},steep\n")
    with pytest.raises(DC2Error, match="sweep_angle_deg must be a number >= 0") as e:
        list_cases(man)
    assert str(man) in str(e.value)
