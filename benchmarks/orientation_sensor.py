"""What an orientation sensor (an IMU) on the probe buys: `dc2 reconstruct --orientation-sensor`.

    python -m benchmarks.orientation_sensor --work W [--patients 16] [--seed 6100] [--out X.md]

Simulates sweeps of patients the bundled model never saw (``dc2 simulate-dataset``, the bundled
model's generator settings, another seed), and writes each one again as a PLUS recording that also
carries an IMU's readings, ``Seq_FrameNNNN_OrientationSensorToTrackerTransform``, as PLUS records
PhidgetSpatial's (:mod:`dc2core.simulate.imu`, as ``dc2 simulate --orientation-sensor`` writes
them): the sensor's own earth frame from the sensor, ``E R_image(t) M^T Err(t)``, with a random
mount ``M`` and earth frame ``E`` per sweep (nobody calibrated the sensor to the image) and an error
``Err(t)``: none, or a gyroscope bias (a rotation about a random axis growing at B deg/s from the
first frame) with white noise of S deg per reading. Each file is then reconstructed as a
user runs it, ``dc2 reconstruct FILE --out DIR [--orientation-sensor OrientationSensorToTracker]``
(a process; the default model; ``--no-segmentation``, which leaves the trajectory as it is), and
the drift rate is read from its report.json (``metrics_vs_tracking``: the file's own tracking,
which the estimate is not given). The table gives the mean drift rate per error level.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.cross_probe import dc2  # `dc2 ARGS` as a process; its wall time

NAME = "OrientationSensorToTracker"
#: (label, gyroscope bias deg/s, white noise deg per reading); None: no sensor
LEVELS = (("no sensor (images only)", None, None), ("IMU, exact", 0.0, 0.0),
          ("IMU, bias 0.1 deg/s, noise 0.05 deg", 0.1, 0.05), ("IMU, bias 0.5 deg/s, noise 0.2 deg", 0.5, 0.2),
          ("IMU, bias 1 deg/s, noise 0.5 deg", 1.0, 0.5))


def sensor_readings(poses, times, bias_deg_s, noise_deg, rng) -> np.ndarray:
    """(T, 4, 4) IMU readings for frame_to_world ``poses`` at ``times`` (:mod:`dc2core.simulate.imu`)."""
    from dc2core.simulate.imu import orientation_readings

    return orientation_readings(poses, times, bias_deg_s=bias_deg_s, noise_deg=noise_deg, rng=rng)


def write_with_sensor(sweep, path: Path, readings) -> Path:
    from dc2core.io import write_plus_metafile

    return write_plus_metafile(sweep, path, overwrite=True, transforms={NAME: readings})


def simulated_sweeps(work: Path, patients: int, seed: int) -> list[Path]:
    """The sweeps of ``work/data`` (simulated there once: the bundled model's generator settings,
    another seed), in the manifest's order; ``benchmarks.sensor_and_mirror`` runs on the same ones."""
    data = work / "data"
    if not (data / "manifest.csv").is_file():
        dc2("simulate-dataset", "--out", data, "--patients", patients, "--sweeps-per-patient", 1, "--seed",
            seed, "--frames", 80, 140, "--height", 240, "--width", 320, "--workers", 2)
    return [data / line.split(",")[3] for line in (data / "manifest.csv").read_text().splitlines()[1:]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, type=Path)
    ap.add_argument("--patients", type=int, default=16)
    ap.add_argument("--seed", type=int, default=6100)
    ap.add_argument("--out", type=Path, default=None, help="a Markdown table (default: stdout)")
    args = ap.parse_args(argv)
    from dc2core.io import read_sweep
    from dc2core.report import sweep_angle_deg

    files = simulated_sweeps(args.work, args.patients, args.seed)
    rng = np.random.default_rng(args.seed)
    imu_dir = args.work / "imu"
    imu_dir.mkdir(parents=True, exist_ok=True)
    drift = {label: [] for label, *_ in LEVELS}
    angles, seconds = [], []
    for f in files:
        s = read_sweep(f, masks=None)
        times = s.timestamps if s.timestamps is not None else 0.05 * np.arange(s.n_frames)
        angles.append(sweep_angle_deg(s.poses))
        for i, (label, bias, noise) in enumerate(LEVELS):
            src = f
            extra = []
            if bias is not None:
                src = write_with_sensor(s, imu_dir / f"{s.name}_{i}.igs.mha",
                                        sensor_readings(s.poses, times, bias, noise, rng))
                extra = ["--orientation-sensor", NAME]
            out = args.work / "runs" / f"{s.name}_{i}"
            seconds.append(dc2("reconstruct", src, "--out", out, "--overwrite", "--no-segmentation", *extra))
            r = json.loads((out / "report.json").read_text())
            drift[label].append(float(r["metrics_vs_tracking"]["drift_rate_percent"]))
            print(f"{s.name} {label}: {drift[label][-1]:.2f} %", file=sys.stderr)
    base = np.array(drift[LEVELS[0][0]])
    lines = [f"{len(files)} sweeps (`dc2 simulate-dataset --patients {args.patients} --sweeps-per-patient 1 --seed "
             f"{args.seed} --frames 80 140 --height 240 --width 320`), true sweep angle {min(angles):.1f}-"
             f"{max(angles):.1f} deg; {np.mean(seconds):.1f} s per `dc2 reconstruct` run.", "",
             "| run | mean drift rate (%) | median | better than images only |", "|---|---|---|---|"]
    for label, *_ in LEVELS:
        d = np.array(drift[label])
        better = "-" if label == LEVELS[0][0] else f"{int((d < base).sum())}/{len(d)}"
        lines.append(f"| {label} | {d.mean():.2f} ± {d.std(ddof=1):.2f} | {np.median(d):.2f} | {better} |")
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
        (args.out.with_suffix(".json")).write_text(json.dumps({"drift_rate_percent": drift, "angles_deg": angles}))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
