"""Two variants tried and not built, measured in-process on the orientation-sensor benchmark's sweeps.

    python -m benchmarks.sensor_and_mirror --work W [--patients 24] [--seed 6100] [--out X.md]

``W/data`` is simulated as :mod:`benchmarks.orientation_sensor` simulates it (the same command and
seed; reused when it is there). For each sweep the default estimator runs once, and then:

- **The sensor's whole rotation** (docs/results.md, "An orientation sensor on the probe"): the IMU
  readings (:func:`dc2core.simulate.imu.orientation_readings`, random mount and earth frame, drawn
  in the benchmark's order) give ``S_0^T S_t``, the image's ``R_0^T R_t`` seen through the mount.
  The mount is found from the sweep itself (a Kabsch fit of the estimate's cumulative rotation
  vectors onto the sensor's), and every gap's rotation (or only its tilt) is taken from the sensor;
  the translations stay as estimated. Beside it, the tilt scaled to the sensor's angle, which is
  what ``--orientation-sensor`` does.
- **The mirror's disagreement** (docs/uncertainty.md): the estimate of the sweep flipped left-right,
  mapped back through the reflection; the distance between the two final frame centres against the
  true final drift, and the drift rate of the two estimates averaged.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: (gyroscope bias deg/s, white noise deg): the orientation-sensor benchmark's IMU levels
LEVELS = ((0.0, 0.0), (0.1, 0.05), (0.5, 0.2), (1.0, 0.5))


def mount_fit(cum_image: np.ndarray, cum_sensor: np.ndarray) -> np.ndarray:
    """(3, 3) rotation M with ``rotvec(sensor) ~ M rotvec(image)`` over the frames (Kabsch)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(cum_image).as_rotvec()
    p = Rotation.from_matrix(cum_sensor).as_rotvec()
    u, _, vt = np.linalg.svd(q.T @ p)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def sensor_rotations(params: np.ndarray, readings: np.ndarray, *, tilt_only: bool) -> np.ndarray:
    """``params`` (T-1, 6) with each gap's rotation (or only its tilt) from the sensor's readings."""
    from dc2core.geometry import integrate, matrix_to_params, params_to_matrix

    f = integrate(np.stack([params_to_matrix(x) for x in params]))
    s = readings[:, :3, :3]
    rel = np.einsum("ji,tjk->tik", s[0], s)  # S_0^T S_t
    m = mount_fit(f[:, :3, :3], rel)
    rimg = np.einsum("ji,tjk,kl->til", m, rel, m)  # M^T (S_0^T S_t) M
    out = np.array(params, dtype=np.float64, copy=True)
    for g in range(len(params)):
        step = np.eye(4)
        step[:3, :3] = rimg[g].T @ rimg[g + 1]
        r = matrix_to_params(step)
        out[g, 3:4 if tilt_only else 6] = r[3:4 if tilt_only else 6]
    return out


def main(argv=None) -> int:
    from scipy.stats import pearsonr, spearmanr

    from benchmarks.orientation_sensor import simulated_sweeps
    from dc2core.estimators import load_estimator
    from dc2core.geometry import integrate, params_to_matrix, rotation_angle_deg
    from dc2core.io import read_sweep
    from dc2core.metrics import trajectory_metrics
    from dc2core.pipeline import with_sweep_angle
    from dc2core.simulate.imu import orientation_readings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, type=Path)
    ap.add_argument("--patients", type=int, default=24)
    ap.add_argument("--seed", type=int, default=6100)
    ap.add_argument("--out", type=Path, default=None, help="a Markdown summary (default: stdout)")
    args = ap.parse_args(argv)
    files = simulated_sweeps(args.work, args.patients, args.seed)  # the orientation-sensor benchmark's sweeps
    data = args.work / "data"
    est = load_estimator(None, device="cpu")
    rng = np.random.default_rng(args.seed)

    def rate(sw, params):
        poses = sw.poses[0] @ integrate(np.stack([params_to_matrix(x) for x in params]))
        return float(trajectory_metrics(sw.poses, poses, spacing=sw.spacing, frame_shape=sw.shape)["drift_rate_percent"])

    keys = ["images"] + [f"{what} {b}/{n}" for what in ("scaled tilt", "all rotations", "tilt profile")
                         for b, n in LEVELS]
    res = {k: [] for k in keys}
    mirror = []  # (true final drift, mirror disagreement, drift rate of the average)
    for f in files:
        sw = read_sweep(f, masks=None)
        times = sw.timestamps if sw.timestamps is not None else 0.05 * np.arange(sw.n_frames)
        e = est.predict(sw.with_(poses=None))
        res["images"].append(rate(sw, e.params))
        for b, n in LEVELS:  # the orientation-sensor benchmark's draws, in its order
            r = orientation_readings(sw.poses, times, bias_deg_s=b, noise_deg=n, rng=rng)
            angle = rotation_angle_deg(r[0][:3, :3].T @ r[-1][:3, :3])
            res[f"scaled tilt {b}/{n}"].append(rate(sw, with_sweep_angle(e, angle).params))
            res[f"all rotations {b}/{n}"].append(rate(sw, sensor_rotations(e.params, r, tilt_only=False)))
            res[f"tilt profile {b}/{n}"].append(rate(sw, sensor_rotations(e.params, r, tilt_only=True)))
        h, w = sw.shape
        flip = sw.with_(frames=np.ascontiguousarray(sw.frames[:, :, ::-1]), poses=None,
                        field=None if sw.field is None else sw.field[:, ::-1])
        d = np.eye(4)
        d[0, 0], d[0, 3] = -1.0, sw.spacing[0] * (w - 1)
        back = d @ est.predict(flip).motions @ d
        p1, p2 = integrate(e.motions), integrate(back)
        c = np.array([sw.spacing[0] * (w - 1) / 2, sw.spacing[1] * (h - 1) / 2, 0, 1])
        m = trajectory_metrics(sw.poses, sw.poses[0] @ p1, spacing=sw.spacing, frame_shape=sw.shape)
        avg = trajectory_metrics(sw.poses, sw.poses[0] @ integrate((e.motions + back) / 2), spacing=sw.spacing,
                                 frame_shape=sw.shape)
        mirror.append((float(m["final_drift_mm"]), float(np.linalg.norm((p1[-1] - p2[-1]) @ c)),
                       float(avg["drift_rate_percent"])))
    base = np.array(res["images"])
    lines = [f"{len(files)} sweeps of `{data}`; mean drift rate (%), median, better than images only.", "",
             "| run | mean | median | better |", "|---|---|---|---|"]
    for k in keys:
        v = np.array(res[k])
        lines.append(f"| {k} | {v.mean():.2f} | {np.median(v):.2f} | {int((v < base).sum())}/{len(v)} |")
    a = np.array(mirror)
    pr, sr = pearsonr(a[:, 0], a[:, 1]), spearmanr(a[:, 0], a[:, 1])
    lines += ["", f"Mirror disagreement vs true final drift: r = {pr.statistic:.2f} (p = {pr.pvalue:.2g}), "
              f"Spearman {sr.statistic:.2f} (p = {sr.pvalue:.2g}); the mirror-averaged estimate's mean drift rate "
              f"{a[:, 2].mean():.2f} % against {base.mean():.2f} %."]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
        args.out.with_suffix(".json").write_text(json.dumps({"drift_rate_percent": res, "mirror": mirror}))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
