"""Frames whose tracking is INVALID in a PLUS recording (dc2core/io/dropout.py): tracked compounding
leaves them out as PLUS does; sensorless work (reconstruct, evaluate) keeps their images and scores
the estimate on the frames whose tracking is valid; training never builds a segment or a gap across
a frame that was left out. Real files with edited statuses, the real estimators; no mocks."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.evaluation import evaluate_sweep, motion_at
from dc2core.geometry import integrate, invert_rigid, poses_to_params
from dc2core.io import read_all_images, read_sweep, write_plus_metafile
from dc2core.metrics import trajectory_metrics
from dc2core.pipeline import compound_sweep, reconstruct
from dc2core.simulate import simulate_sweep

T = 20
BAD_TRACKING = [2, 9, 10, 11]  # file frames whose ImageToReferenceTransformStatus is INVALID
BAD_IMAGE = [17]  # ... whose ImageStatus is INVALID (no image: always left out)


def with_statuses(src: Path, dst: Path, tracking=(), image=()) -> Path:
    """A copy of the uncompressed PLUS metafile ``src`` with some frames' statuses set INVALID."""
    b = src.read_bytes()
    k = b.index(b"ElementDataFile")
    head = b[:k].decode()
    for i in tracking:
        old = f"Seq_Frame{i:04d}_ImageToReferenceTransformStatus = OK"
        assert old in head
        head = head.replace(old, old[:-2] + "INVALID")
    for i in image:
        old = f"Seq_Frame{i:04d}_ImageStatus = OK"
        assert old in head
        head = head.replace(old, old[:-2] + "INVALID")
    dst.write_bytes(head.encode() + b[k:])
    mask = src.with_name(src.name.replace(".igs.mha", "_mask.igs.mha"))
    if mask.is_file():  # the masks, one per file frame, beside the copy
        dst.with_name(dst.name.replace(".igs.mha", "_mask.igs.mha")).write_bytes(mask.read_bytes())
    return dst


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inv")
    ok = d / "ok.igs.mha"
    write_plus_metafile(simulate_sweep(5, n_frames=T, height=96, width=128), ok, compress=False, write_masks=True)
    return {"ok": ok, "tracking": with_statuses(ok, d / "bad.igs.mha", tracking=BAD_TRACKING),
            "both": with_statuses(ok, d / "both.igs.mha", tracking=BAD_TRACKING, image=BAD_IMAGE),
            "first": with_statuses(ok, d / "first.igs.mha", tracking=[0, 1, 2]), "dir": d}


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tinymodel import save_tiny_model

    return save_tiny_model(tmp_path_factory.mktemp("model") / "tiny.safetensors", [0.1, 0.1, 0.2, 0.2, 0.1, 0.1])


def valid(n=T, tracking=BAD_TRACKING, image=()):
    return np.array([k for k in range(n) if k not in tracking and k not in image])


def test_reader_records_what_it_left_out_and_why(files):
    ok = read_sweep(files["ok"])
    s = read_sweep(files["both"])  # the default: left out, images too, as PLUS does
    kept = valid(image=BAD_IMAGE)
    assert s.n_frames == kept.size and s.meta["kept_frames"] == kept.tolist()
    assert s.meta["dropped_frames"] == sorted(BAD_TRACKING + BAD_IMAGE)
    assert s.meta["tracking_invalid_frames"] == BAD_TRACKING and s.meta["image_invalid_frames"] == BAD_IMAGE
    np.testing.assert_array_equal(s.frames, ok.frames[kept])
    np.testing.assert_allclose(s.poses, ok.poses[kept], atol=1e-9)
    w = s.meta["read_warnings"]
    assert any("1 of 20 frames left out (file frames 17): their image status is not OK" in x for x in w)
    assert any("4 of 20 frames left out, images too (file frames 2, 9-11)" in x and "ImageToReference" in x for x in w)
    # kept: every image, untracked, and which frames have valid tracking
    k = read_sweep(files["both"], invalid_tracking="keep")
    assert k.poses is None and k.n_frames == T - 1 and k.spacing == s.spacing
    np.testing.assert_array_equal(k.frames, ok.frames[valid(tracking=(), image=BAD_IMAGE)])
    assert [k.meta["kept_frames"][i] for i in k.meta["tracked_frames"]] == kept.tolist()
    assert any("have no valid tracking (file frames 2, 9-11)" in x for x in k.meta["read_warnings"])
    # read_all_images: the images, and the tracked frames among them (same pixels, masks, poses)
    sweep, truth = read_all_images(files["both"])
    idx = np.asarray(sweep.meta["tracked_frames"])
    np.testing.assert_array_equal(truth.frames, sweep.frames[idx])
    np.testing.assert_array_equal(truth.masks, sweep.masks[idx])
    np.testing.assert_allclose(truth.poses, ok.poses[kept], atol=1e-9)
    same, same_truth = read_all_images(files["ok"])
    assert same_truth is same and same.poses is not None


def test_sensorless_estimate_uses_every_image_and_scores_the_tracked_frames(files, tiny_model):
    rec_ok = reconstruct(files["ok"], model=tiny_model)
    rec = reconstruct(files["tracking"], model=tiny_model)
    # the same frames, the same estimator: the same estimate (the INVALID statuses change nothing)
    assert rec.report["frames"] == T and rec.motion.shape == (T - 1, 6)
    np.testing.assert_array_equal(rec.motion, rec_ok.motion)
    np.testing.assert_allclose(rec.poses, rec_ok.poses, atol=1e-12)
    assert rec.report["prostate_volume_cc"] == pytest.approx(rec_ok.report["prostate_volume_cc"], rel=1e-9)
    # the metrics: the estimated trajectory at the frames whose tracking is valid, against them
    idx = valid()
    m = rec.report["metrics_vs_tracking"]
    assert m["n_frames"] == idx.size and f"the {idx.size} of {T} frames whose tracking is valid" in m["metrics_on"]
    ok = read_sweep(files["ok"])
    true = ok.poses[idx]
    pred = integrate(rec_ok.motion)[idx]
    pred = true[0] @ invert_rigid(pred[0]) @ pred  # anchored at the first tracked pose
    expect = trajectory_metrics(true, pred, spacing=ok.spacing, frame_shape=ok.shape)
    for key in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "drift_rate_percent"):
        assert m[key] == pytest.approx(expect[key], rel=1e-9, abs=1e-9), key
    # the gap across 9-11 is the estimated motion composed over 8 -> 12, not one estimated gap
    np.testing.assert_allclose(motion_at(rec_ok.motion, idx)[idx.tolist().index(8)],
                               poses_to_params(integrate(rec_ok.motion)[[8, 12]])[0], atol=1e-12)
    assert 0 < m["dice"] <= 1  # the given masks of the tracked frames, posed by both trajectories
    assert any("4 of 20 frames have no valid tracking" in w for w in rec.report["warnings"])
    assert not any("no valid tracking" in w for w in rec_ok.report["warnings"])


def test_first_pose_anchor_when_the_first_frames_are_untracked(files, tiny_model):
    rec = reconstruct(files["first"], model=tiny_model, anchor="first-pose", evaluate=False)
    ok = read_sweep(files["ok"])
    np.testing.assert_allclose(rec.poses[3], ok.poses[3], atol=1e-9)  # the first tracked frame at its pose
    rec_ok = reconstruct(files["ok"], model=tiny_model, evaluate=False)
    np.testing.assert_array_equal(rec.motion, rec_ok.motion)


def test_compound_leaves_them_out_and_says_so(files):
    rec = compound_sweep(files["tracking"], segmentation="none")
    assert rec.report["frames"] == T - len(BAD_TRACKING)
    assert any("left out, images too" in w and "PLUS's VolumeReconstructor" in w for w in rec.report["warnings"])


def test_cli_reconstruct_warns_once_and_in_the_report(files, tiny_model, tmp_path):
    out = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "dc2core", "reconstruct", str(files["tracking"]), "--model",
                        str(tiny_model), "--out", str(out), "--progress-format", "none"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("4 of 20 frames have no valid tracking") == 1
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == T and report["metrics_vs_tracking"]["n_frames"] == T - len(BAD_TRACKING)
    assert sum("no valid tracking" in w for w in report["warnings"]) == 1


def test_evaluate_scores_the_tracked_frames_and_fits_within_runs(files, tmp_path, capsys):
    d = tmp_path / "ds"
    d.mkdir()
    import shutil

    # the linear fit trains on a copy of the test case 'bad' (its invalid frames are the point): a copy is the same
    # sweep to the leakage check, so it is scored with --allow-training-data, as a user would have to
    shutil.copy(files["tracking"], d / "tr.igs.mha")
    (d / "manifest.csv").write_text("case,patient,split,path\n"
                                    f"bad,p1,test,{files['tracking']}\nok,p2,test,{files['ok']}\n"
                                    "tr,p3,train,tr.igs.mha\n")
    out = tmp_path / "ev"
    assert main(["evaluate", "--method", "linear", "--data", str(d), "--out", str(out), "--no-plots",
                 "--progress-format", "none"]) == 2  # refused: 'bad' is 'tr' under another name
    assert "bad (train)" in capsys.readouterr().err
    assert main(["evaluate", "--method", "linear", "--data", str(d), "--out", str(out), "--no-plots",
                 "--progress-format", "none", "--allow-training-data"]) == 0
    assert capsys.readouterr().err.count("4 of 20 frames have no valid tracking") == 1
    rows = {r["case"]: r for r in json.loads((out / "cases.json").read_text())}
    idx = valid()
    assert rows["ok"]["n_frames"] == T and "metrics_on" not in rows["ok"]
    assert rows["bad"]["n_frames"] == idx.size and "whose tracking is valid" in rows["bad"]["metrics_on"]
    assert "no valid tracking" in rows["bad"]["read_warnings"]
    # the same estimate of the same images: the ok sweep's metrics on the tracked frames
    ok = read_sweep(files["ok"])
    est = json.loads((out / "estimator.json").read_text())
    pred = np.tile(est["params"], (T - 1, 1))
    expect = evaluate_sweep(ok.subset(idx), pred, index=idx)
    for key in ("distance_error_mm", "final_drift_mm", "drift_rate_percent", "corr_tz"):
        assert rows["bad"][key] == pytest.approx(expect[key], rel=1e-9, abs=1e-12), key
    assert np.loadtxt(out / "motion" / "bad.csv", delimiter=",", skiprows=1).shape == (idx.size - 1, 12)
    # the linear fit (the mean gap) on the train split never took a gap across frames left out
    gaps = poses_to_params(ok.poses)
    within = [g for g in range(T - 1) if g in idx and g + 1 in idx]
    np.testing.assert_allclose(est["params"], gaps[within].mean(0), atol=1e-9)


def test_training_segments_never_span_a_dropout(files, tmp_path):
    from dc2core.config import preset
    from dc2core.training.data import load_cases, segment_labels, training_data_summary

    d = tmp_path / "ds"
    d.mkdir()
    (d / "manifest.csv").write_text(f"case,patient,split,path\nbad,p1,train,{files['both']}\n")
    cfg = preset("small").override(model={"n_frames": 4, "size": 32}, preprocess={"size": 32})
    cases = load_cases(d, cfg)
    # runs of consecutive file frames: 0-1 (too short for N+1 = 5), 3-8, 12-16, 18-19 (too short)
    assert [c.case for c in cases] == ["bad_f3-8", "bad_f12-16"]
    ok = read_sweep(files["ok"])
    for c, (a, b) in zip(cases, [(3, 8), (12, 16)]):
        fwd, rev = segment_labels(ok.poses[a:b + 1], 4)
        np.testing.assert_allclose(c.labels, fwd, atol=1e-9)
        np.testing.assert_allclose(c.rev_labels, rev, atol=1e-9)
        np.testing.assert_allclose(c.poses, ok.poses[a:b + 1], atol=1e-9)
    drop = training_data_summary(cases)["dropouts"]
    assert drop["frames_left_out"] == 5 and drop["runs_used"] == 2 and drop["runs_skipped"] == 2
    assert drop["frames_in_skipped_runs"] == 4 and drop["per_sweep"][0]["runs_skipped"] == [[0, 1], [18, 19]]


def test_calibrate_fits_within_runs_and_records_them(files, tmp_path, capsys):
    d = files["dir"]
    paths = []
    for seed in (5, 6, 7):  # one probe (seed 5's), three patients
        p = tmp_path / f"s{seed}.igs.mha"
        write_plus_metafile(simulate_sweep(5, patient_seed=seed, n_frames=24, height=96, width=128), p, compress=False)
        paths.append(p)
    out = tmp_path / "probe.json"
    mid = with_statuses(paths[0], tmp_path / "mid.igs.mha", tracking=[11])  # runs 0-10 and 12-23
    assert main(["calibrate", str(mid), *map(str, paths[1:]), "--out", str(out), "--progress-format", "none"]) == 0
    printed = capsys.readouterr()
    assert "mid: 1 of 24 frames left out" in printed.err and "cut into 4 runs" in printed.out
    spec = json.loads(out.read_text())
    prov = spec["provenance"]
    assert [s["name"] for s in prov["sweeps"]] == ["mid", "s6", "s7"]  # the files; the runs under dropouts
    assert prov["n_gaps"] == 10 + 11 + 23 + 23 and prov["dropouts"]["runs_used"] == 2
    assert "leave-one-out over the 3 sweeps (4 runs" in spec["uncertainty"]["calibrated_on"]
    # a sweep with no run of MIN_FRAMES consecutive frames is refused, naming it
    short = with_statuses(files["ok"], d / "holes.igs.mha", tracking=[5, 11, 17])
    assert main(["calibrate", str(short), "--out", str(tmp_path / "x.json"), "--progress-format", "none"]) == 2
    assert "holes.igs.mha" in capsys.readouterr().err
