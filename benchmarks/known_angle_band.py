"""The drift band of a sweep whose angle is given (``--sweep-angle``, ``--orientation-sensor``).

    python -m benchmarks.known_angle_band [--work W] [--error 2] [--install] [--out X.md]

With the tilt's total given, the estimator's ordinary band (``python -m benchmarks.uncertainty``)
allows for a scale error that is gone, and overstates the drift by several times
(docs/results.md, "An orientation sensor on the probe"). This fits a band for that case
(:func:`dc2core.uncertainty.fit_known_angle_model`): on ``benchmarks.uncertainty``'s calibration
sweeps and 30 more of the same generator (``calibration-2``; the same simulated sets and work
folder, the bundled default's ``dc2 evaluate`` motion files), each estimate's tilt scaled to the sweep's true angle off by a Gaussian error of
``--error`` degrees (std), as a stepper's dial or an orientation sensor would give it. It then
checks the band on the test and one-probe sets: each sweep's estimate scaled to its true angle off
by an independent draw of the same error (and of 0 and twice it, to show what a better or a worse
angle does), its true final drift (frame centre, first frames aligned) against the band's p90.
``--install`` adds the band to the bundled default's band file, beside the bands without a given
angle (``dc2core/weights/dc2net_small_registered.uncertainty.json``).
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.uncertainty import BUNDLED, SETS, check_geometry, evaluate, geometry_args, model_work, simulate


def cases_of(work: Path, mwork: Path, name: str) -> list:
    """(true, estimated, frame shape, spacing) per sweep of a set, from the evaluation's motion files."""
    from dc2core.io import read_sweep
    from benchmarks.drift_attribution import read_motion

    with open(work / f"{name}-eval" / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        t, e = read_motion(mwork / f"eval-{name}" / "motion" / f"{r['case']}.csv")
        s = read_sweep(r["path"], masks=None)
        out.append((t, e, s.shape, s.spacing))
    return out


def check(band, cases, error_std: float, seed: int) -> dict:
    from dc2core.uncertainty import _final_centre_drift, known_angle_cases, propagate

    scaled = known_angle_cases(cases, error_std, seed=seed)
    drift = np.array([_final_centre_drift(*c) for c in scaled])
    p90 = np.array([propagate(e, band, frame_shape=sh, spacing=sp).final_drift_mm_p90 for _, e, sh, sp in scaled])
    return {"sweeps": len(cases), "coverage": float((drift <= p90).mean()), "mean_p90_mm": float(p90.mean()),
            "mean_drift_mm": float(drift.mean()), "ratio": float(p90.mean() / drift.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="benchmark-work/uncertainty", help="benchmarks.uncertainty's work folder")
    ap.add_argument("--patients", type=int, default=30)
    ap.add_argument("--error", type=float, default=2.0, help="the given angle's error (std, degrees) calibrated for")
    ap.add_argument("--calibrate-on", nargs="+", default=["calibration", "calibration-2"],
                    choices=["calibration", "calibration-2"],
                    help="the generator's sets the band is fitted on (default both: 60 sweeps)")
    ap.add_argument("--frames", type=int, nargs=2, metavar=("MIN", "MAX"), help="frames per sweep (default 80 140)")
    ap.add_argument("--height", type=int, help="frame height (default 240, the bundled DC2-Net's training size)")
    ap.add_argument("--width", type=int, help="frame width (default 320)")
    ap.add_argument("--install", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from dc2core.uncertainty import (fit_known_angle_model, load_drift_models, merge_bands, propagate,
                                     save_drift_models, select_band)

    t0 = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    geometry = geometry_args(args.frames, args.height, args.width)
    check_geometry(work, geometry)
    names = list(dict.fromkeys([*args.calibrate_on, "test", "one-probe"]))
    data = {name: simulate(work, name, args.patients, geometry) for name in names}
    mwork = model_work(work, BUNDLED)
    mwork.mkdir(parents=True, exist_ok=True)
    cases = {name: (evaluate(mwork, BUNDLED, data[name], name), cases_of(work, mwork, name))[1] for name in data}
    seed = SETS[args.calibrate_on[0]][0]
    cal = [c for name in args.calibrate_on for c in cases[name]]
    seeds = " and ".join(str(SETS[name][0]) for name in args.calibrate_on)
    band = fit_known_angle_model(cal, args.error, seed=seed,
                                 calibrated_on=f"{len(cal)} sweeps simulated by `python -m benchmarks.uncertainty` "
                                               f"(simulate-dataset --seed {seeds} {' '.join(geometry)}), each estimate's "
                                               f"tilt scaled to its true angle off by N(0, {args.error:g} deg)")
    ordinary = select_band(load_drift_models(BUNDLED.with_name("dc2net_small_registered.uncertainty.json")),
                           cases["test"][0][3])
    rows = []
    for name in ("test", "one-probe"):
        for err in (0.0, args.error, 2 * args.error):
            r = check(band, cases[name], err, seed=SETS[name][0])
            rows.append({"set": name, "angle error (std, deg)": err, **r})
        from dc2core.uncertainty import _final_centre_drift, known_angle_cases

        scaled = known_angle_cases(cases[name], args.error, seed=SETS[name][0])
        p90 = np.array([propagate(e, ordinary, frame_shape=sh, spacing=sp).final_drift_mm_p90 for _, e, sh, sp in scaled])
        drift = np.array([_final_centre_drift(*c) for c in scaled])
        rows.append({"set": name, "angle error (std, deg)": f"{args.error:g}, ordinary band", "sweeps": len(scaled),
                     "coverage": float((drift <= p90).mean()), "mean_p90_mm": float(p90.mean()),
                     "mean_drift_mm": float(drift.mean()), "ratio": float(p90.mean() / drift.mean())})
    if args.install:
        target = BUNDLED.with_name("dc2net_small_registered.uncertainty.json")
        bands = merge_bands(load_drift_models(target), band)
        save_drift_models(bands, target)
        print(f"[known-angle band] installed into {target} ({len(bands)} bands)")
    lines = [f"`python -m benchmarks.known_angle_band --work {args.work} --error {args.error:g} --calibrate-on "
             f"{' '.join(args.calibrate_on)} {' '.join(geometry)}"
             f"{' --install' if args.install else ''}` ({time.perf_counter() - t0:.0f} s with the sets simulated and "
             "evaluated)", "",
             "| set | angle error (std, deg) | sweeps | coverage | mean p90 (mm) | mean true drift (mm) | p90 / drift |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['set']} | {r['angle error (std, deg)']} | {r['sweeps']} | {100 * r['coverage']:.0f} % | "
                     f"{r['mean_p90_mm']:.2f} | {r['mean_drift_mm']:.2f} | {r['ratio']:.2f} |")
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        Path(args.out).with_suffix(".json").write_text(json.dumps({"rows": rows, "band": band.to_dict()}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
