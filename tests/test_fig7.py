"""benchmarks/fig7.py: reconstructions with the tracked and estimated trajectories, rendered off-screen."""
import numpy as np

from benchmarks.fig7 import case_panels, estimated_poses, plot_fig7
from dc2core.cli import main
from dc2core.geometry import poses_to_params
from dc2core.io import read_sweep
from dc2core.io.manifest import read_manifest


def _dataset(tmp_path):
    out = tmp_path / "data"
    assert main(["simulate-dataset", "--out", str(out), "--patients", "3", "--seed", "3", "--frames", "8",
                 "--height", "64", "--width", "80", "--progress-format", "none"]) == 0
    return out


def _motion_csv(path, true_params, pred_params):
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [f"{w}_{d}" for w in ("true", "pred") for d in ("tx", "ty", "tz", "ax", "ay", "az")]
    np.savetxt(path, np.hstack([true_params, pred_params]), delimiter=",", header=",".join(cols), comments="")


def test_fig7_panels_share_a_grid_and_the_true_motion_gives_the_tracked_volume(tmp_path):
    data = _dataset(tmp_path)
    row = next(r for r in read_manifest(data) if r["split"] == "test")
    sweep = read_sweep(row["path"])
    true = poses_to_params(sweep.poses)
    _motion_csv(tmp_path / "perfect" / "motion" / f"{row['case']}.csv", true, true)
    slow = true * 0.5
    _motion_csv(tmp_path / "slow" / "motion" / f"{row['case']}.csv", true, slow)
    perfect = estimated_poses(tmp_path / "perfect" / "motion" / f"{row['case']}.csv", sweep.poses[0])
    np.testing.assert_allclose(perfect, sweep.poses, atol=1e-3)
    panels = case_panels(sweep, {"truth": sweep.poses, "perfect": perfect,
                                 "slow": estimated_poses(tmp_path / "slow" / "motion" / f"{row['case']}.csv",
                                                         sweep.poses[0])})
    assert all(p["grid"] is panels[0]["grid"] for p in panels)
    np.testing.assert_allclose(panels[1]["volume"], panels[0]["volume"], atol=1.0)
    assert np.abs(panels[2]["volume"] - panels[0]["volume"]).max() > 10   # a wrong trajectory shows
    assert panels[0]["segmentation"].shape == panels[0]["volume"].shape

    paths = plot_fig7(data, {"A": tmp_path / "perfect", "B": tmp_path / "slow"}, [row["case"], "nope"],
                      tmp_path / "figs")
    assert [p.name for p in paths] == [f"fig7_{row['case']}.png"]
    import cv2

    img = cv2.imread(str(paths[0]))
    assert img.shape[:2] == (600, 1800) and img.std() > 1
