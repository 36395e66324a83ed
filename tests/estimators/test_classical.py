"""Classical motion estimators (linear motion, speckle decorrelation) on small synthetic speckle
sweeps with known motion, through the estimator protocol and its registry."""
import json

import numpy as np
import pytest
from scipy import ndimage

from dc2core.estimators import LinearMotion, MotionEstimate, SpeckleDecorrelation, load_estimator
from dc2core.estimators.classical import fit_plane, inplane_shift, plane_to_params
from dc2core.errors import DC2Error, FileFormatError, SweepError
from dc2core.geometry import integrate, params_to_matrix
from dc2core.sweep import Sweep

SPACING = (0.2, 0.2)
VOXEL = 0.1
ORIGIN = np.array([-1.0, -1.0, -0.5])  # world (x, y, z) mm of voxel (0, 0, 0)


@pytest.fixture(scope="module")
def volume():
    """Fully developed speckle: envelope of filtered complex noise, (z, y, x), 0.1 mm voxels,
    speckle ~0.4 mm along z and ~0.25 mm in-plane (larger than a 0.2 mm pixel)."""
    rng = np.random.default_rng(0)
    shape, sigma = (90, 130, 130), (4.0, 2.5, 2.5)
    re = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    im = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    return np.hypot(re, im).astype(np.float32)


def render(vol, poses, shape=(48, 48)):
    """Resample the volume on each posed frame (pixel (i, j) at (j sx, i sy, 0))."""
    h, w = shape
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pts = np.stack([jj * SPACING[0], ii * SPACING[1], 0 * ii, 1 + 0 * ii], -1).reshape(-1, 4).astype(float)
    frames = []
    for f in poses:
        wp = (pts @ f.T)[:, :3]
        idx = ((wp - ORIGIN) / VOXEL)[:, ::-1].T  # (z, y, x) voxel indices
        frames.append(ndimage.map_coordinates(vol, idx, order=1, mode="reflect").reshape(h, w))
    return np.array(frames, np.float32)


def make_sweep(vol, params):
    poses = integrate(np.asarray(params, float))
    return Sweep(render(vol, poses), SPACING, poses=poses, name="synthetic")


def constant(t, tx=0.0, ty=0.0, tz=0.15):
    p = np.zeros((t, 6))
    p[:, :3] = tx, ty, tz
    return p


@pytest.fixture(scope="module")
def train(volume):
    rng = np.random.default_rng(1)
    out = []
    for _ in range(3):
        p = np.zeros((20, 6))
        p[:, 2] = rng.uniform(0.05, 0.3, 20)
        p[:, 0] = rng.uniform(-0.2, 0.2, 20)
        out.append(make_sweep(volume, p))
    return out


@pytest.fixture(scope="module")
def decor(train):
    return SpeckleDecorrelation().fit(train)


# -- linear motion ------------------------------------------------------------------

def test_linear_motion_is_the_training_mean(train, tmp_path):
    lm = LinearMotion()
    mean = lm.fit(train)
    from dc2core.geometry import poses_to_params

    expect = np.concatenate([poses_to_params(s.poses) for s in train]).mean(axis=0)
    np.testing.assert_allclose(mean, expect)
    sweep = train[0].subset(slice(0, 7))
    est = lm.predict(sweep)
    assert isinstance(est, MotionEstimate) and est.std is None and est.warnings == ()
    pred = est.params
    assert pred.shape == (6, 6) and np.allclose(pred, expect)
    np.testing.assert_allclose(est.motions, params_to_matrix(pred))
    back = load_estimator(lm.save(tmp_path / "lin.json"))
    assert isinstance(back, LinearMotion)
    np.testing.assert_allclose(back.predict(sweep).params, pred)


def test_linear_motion_errors(train):
    with pytest.raises(DC2Error, match="before fit"):
        LinearMotion().predict(train[0])
    untracked = Sweep(train[0].frames, SPACING)
    with pytest.raises(SweepError, match="tracked"):
        LinearMotion().fit([untracked])
    with pytest.raises(DC2Error, match="at least one"):
        LinearMotion().fit([])


# -- speckle decorrelation -----------------------------------------------------------

def test_inplane_shift_sign_and_size(volume):
    sweep = make_sweep(volume, constant(3, tx=0.1, ty=-0.05, tz=0.0))
    dx, dy = inplane_shift(sweep.frames[0], sweep.frames[1])
    assert dx == pytest.approx(-0.1 / SPACING[0], abs=0.05)  # content moves opposite to the probe
    assert dy == pytest.approx(0.05 / SPACING[1], abs=0.05)


def test_calibrated_curve_is_plausible(decor):
    assert len(decor.sigma_mm) == decor.n_bands and decor.sign == 1.0
    assert all(0.2 < s < 0.6 for s in decor.sigma_mm)  # speckle is ~0.4 mm long along z
    assert all(0.8 < a <= 1.0 for a in decor.amplitude)


@pytest.mark.parametrize("tx, ty", [(0.0, 0.0), (0.1, -0.05)])
def test_decorrelation_recovers_elevational_steps(volume, decor, tx, ty):
    sweep = make_sweep(volume, constant(15, tx=tx, ty=ty, tz=0.15))
    est = decor.predict(sweep).params
    assert est.shape == (15, 6)
    assert est[:, 2].mean() == pytest.approx(0.15, rel=0.2)
    assert np.median(np.abs(est[:, 2] - 0.15)) < 0.05
    np.testing.assert_allclose(est[:, 0].mean(), tx, atol=0.02)
    np.testing.assert_allclose(est[:, 1].mean(), ty, atol=0.02)


def test_decorrelation_distinguishes_step_sizes(volume, decor):
    slow = decor.predict(make_sweep(volume, constant(8, tz=0.08))).params[:, 2].mean()
    fast = decor.predict(make_sweep(volume, constant(8, tz=0.25))).params[:, 2].mean()
    assert slow < fast
    assert fast == pytest.approx(0.25, rel=0.25)


def test_sign_comes_from_the_training_mean(volume, train):
    back = [Sweep(s.frames[::-1].copy(), SPACING, poses=s.poses[::-1].copy()) for s in train]
    model = SpeckleDecorrelation().fit(back)
    assert model.sign == -1.0
    est = model.predict(make_sweep(volume, constant(6, tz=0.15))).params
    assert (est[:, 2] < 0).all()  # the known limit: correlation cannot see the direction


def test_plane_fit_recovers_tilt():
    m = params_to_matrix([0, 0, 0.3, 1.5, -2.0, 0])
    x, y = np.meshgrid(np.linspace(0, 10, 6), np.linspace(0, 20, 6))
    pts = np.stack([x.ravel(), y.ravel(), 0 * x.ravel(), 1 + 0 * x.ravel()], 1)
    z = (pts @ m.T)[:, 2]
    tz, ax, ay = plane_to_params(fit_plane(z, pts[:, 0], pts[:, 1]))
    assert tz == pytest.approx(0.3) and ax == pytest.approx(1.5) and ay == pytest.approx(-2.0)


def test_decorrelation_json_round_trip(decor, volume, tmp_path):
    path = decor.save(tmp_path / "dec.json")
    back = load_estimator(path)
    assert isinstance(back, SpeckleDecorrelation)
    sweep = make_sweep(volume, constant(4))
    np.testing.assert_allclose(back.predict(sweep).params, decor.predict(sweep).params)


def test_decorrelation_warns_about_gaps_without_patches(decor, volume):
    """A gap with no usable patch has no out-of-plane information: set to 0, warned and counted."""
    sweep = make_sweep(volume, constant(4, tz=0.15))
    frames = sweep.frames.copy()
    frames[2] = frames[2].mean()  # a flat frame: gaps 1 and 2 have no usable patch
    est = decor.predict(sweep.with_(frames=frames))
    assert est.details["gaps_without_elevation"] == [1, 2]
    assert len(est.warnings) == 1 and "2 of 4 gaps" in est.warnings[0]
    assert (est.params[[1, 2], 2:5] == 0).all() and (est.params[[0, 3], 2] > 0).all()
    assert decor.predict(sweep).warnings == ()


def test_decorrelation_errors(train, tmp_path):
    with pytest.raises(DC2Error, match="before fit"):
        SpeckleDecorrelation().predict(train[0])
    flat = Sweep(np.zeros((5, 48, 48), np.float32), SPACING, poses=train[0].poses[:5])
    with pytest.raises(DC2Error, match="calibrate"):
        SpeckleDecorrelation().fit([flat])
    tiny = Sweep(np.ones((3, 10, 10), np.float32), SPACING, poses=train[0].poses[:3])
    with pytest.raises(SweepError, match="too small"):
        SpeckleDecorrelation().fit([tiny])


@pytest.mark.parametrize("content, match", [("not json", "cannot read"), (json.dumps({"kind": "nope"}), "kind"),
                                            (json.dumps({"kind": "linear", "params": [1, 2]}), "6 params"),
                                            (json.dumps({"kind": "decorrelation"}), "missing")])
def test_load_estimator_rejects_bad_files(tmp_path, content, match):
    p = tmp_path / "m.json"
    p.write_text(content)
    with pytest.raises(FileFormatError, match=match):
        load_estimator(p)


def test_load_estimator_missing_file_and_foreign_object(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        load_estimator(tmp_path / "nope.json")
    with pytest.raises(DC2Error, match="protocol"):
        load_estimator(42)


# -- dc2 evaluate with the baselines (end to end on a tiny dataset) ------------------------

def _masked_sweep(vol, params, name):
    s = make_sweep(vol, params)
    h, w = s.shape
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pts = np.stack([jj * SPACING[0], ii * SPACING[1], 0 * ii, 1 + 0 * ii], -1).reshape(-1, 4).astype(float)
    centre = np.array([4.8, 4.8, 1.2])  # a 2 mm ball the sweep passes through
    masks = np.array([(np.linalg.norm((pts @ f.T)[:, :3] - centre, axis=1) < 2.0).reshape(h, w) for f in s.poses])
    frames = np.clip(s.frames / s.frames.max() * 255, 0, 255).astype(np.uint8)
    return Sweep(frames, SPACING, poses=s.poses, masks=masks.astype(np.uint8), name=name)


@pytest.fixture(scope="module")
def dataset(volume, tmp_path_factory):
    from dc2core.io import write_plus_metafile

    root = tmp_path_factory.mktemp("dataset")
    rng = np.random.default_rng(5)
    lines = ["case,patient,split,path,mask_path"]
    for k, split in enumerate(["train", "train", "test", "test"]):
        p = np.zeros((16, 6))
        p[:, 2] = rng.uniform(0.1, 0.2, 16)
        p[:, 0] = rng.uniform(-0.05, 0.05, 16)
        s = _masked_sweep(volume, p, f"case{k}")
        write_plus_metafile(s, root / f"case{k}.igs.mha", write_masks=True)
        lines.append(f"case{k},p{k},{split},case{k}.igs.mha,")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.mark.parametrize("method", ["linear", "decorrelation"])
def test_evaluate_command(dataset, tmp_path, method):
    from dc2core.cli import main

    out = tmp_path / method
    rc = main(["evaluate", "--method", method, "--data", str(dataset), "--out", str(out), "--progress-format", "none"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cases"] == 2 and summary["label"] == method
    for k in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "drift_rate_percent", "gpe_mm", "dice",
              "volume_error_cc", "corr_tz"):
        assert k in summary["summary"], k
    assert 0 <= summary["summary"]["dice"]["mean"] <= 1
    assert summary["summary"]["final_drift_mm"]["mean"] < 5.0  # 16 gaps of ~0.15 mm: a sane bound
    assert (out / "cases.csv").read_text().count("\n") == 3
    assert sorted(p.name for p in (out / "motion").iterdir()) == ["case2.csv", "case3.csv"]
    assert (out / "plots" / "summary.png").stat().st_size > 0
    fitted = load_estimator(out / "estimator.json")
    assert fitted.kind == method and summary["fitted"] == fitted.describe()
    # The fitted file is a --model for dc2 evaluate too, with the same figures.
    out2 = tmp_path / f"{method}-as-model"
    assert main(["evaluate", "--model", str(out / "estimator.json"), "--data", str(dataset), "--out", str(out2),
                 "--progress-format", "none", "--no-plots"]) == 0
    again = json.loads((out2 / "summary.json").read_text())["summary"]
    assert again["final_drift_mm"]["mean"] == pytest.approx(summary["summary"]["final_drift_mm"]["mean"])


def test_evaluate_perfect_estimate_scores_zero(dataset):
    from dc2core.cli.evaluate import load_case, read_manifest
    from dc2core.evaluation import evaluate_sweep
    from dc2core.geometry import poses_to_params

    row = [r for r in read_manifest(dataset) if r["split"] == "test"][0]
    sweep = load_case(row)
    m = evaluate_sweep(sweep, poses_to_params(sweep.poses))
    assert m["final_drift_mm"] == pytest.approx(0, abs=1e-6) and m["dice"] == pytest.approx(1.0)
    assert m["volume_error_cc"] == pytest.approx(0, abs=1e-9) and m["corr_tz"] == pytest.approx(1.0)


def test_evaluate_split_all(dataset, tmp_path, capsys):
    """--split all scores every case of the manifest; with --method (fitted on split=train) it
    would score the sweeps it was fitted on, so it is refused and nothing is written. The fitted
    estimator.json records its training cases: as a --model on the same set, --split all is
    refused too, and scored with --allow-training-data, those cases flagged."""
    from dc2core.cli import main

    fitted = tmp_path / "fit"
    assert main(["evaluate", "--method", "linear", "--data", str(dataset), "--out", str(fitted), "--no-plots",
                 "--progress-format", "none"]) == 0
    out = tmp_path / "all"
    capsys.readouterr()
    args = ["evaluate", "--model", str(fitted / "estimator.json"), "--data", str(dataset), "--split", "all",
            "--out", str(out), "--no-plots", "--progress-format", "none"]
    assert main(args) == 2 and not out.exists()
    assert "2 of the 4 all cases were seen by the model" in capsys.readouterr().err
    assert main(args + ["--allow-training-data"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cases"] == 4 and summary["split"] == "all"
    assert sorted(p.name for p in (out / "motion").iterdir()) == [f"case{k}.csv" for k in range(4)]
    assert sorted(o["case"] for o in summary["leakage"]["overlap"]) == ["case0", "case1"]
    assert [c.get("seen_in_training") for c in summary["cases"]] == ["train", "train", None, None]
    capsys.readouterr()
    assert main(["evaluate", "--method", "linear", "--data", str(dataset), "--split", "all",
                 "--out", str(tmp_path / "refused"), "--progress-format", "none"]) == 2
    assert "--split all with --method linear" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()


def test_evaluate_rejects_missing_split_and_manifest(dataset, tmp_path):
    from dc2core.cli import main

    assert main(["evaluate", "--method", "linear", "--data", str(dataset), "--split", "val",
                 "--out", str(tmp_path / "o")]) == 2
    assert main(["evaluate", "--method", "linear", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
