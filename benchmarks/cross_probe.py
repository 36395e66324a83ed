"""Cross-probe benchmark (issue 13, first measurement): motion estimates on probe families.

For each of two probe families (``dc2 simulate-dataset --probe-family``), a few calibration
sweeps and a few test sweeps with seeds used nowhere else are simulated. Each family's test
sweeps are then estimated by

- **registration**: in-plane motion by registration, out-of-plane 0 (no calibration);
- **hybrid, 1 / 4 sweeps**: ``dc2 calibrate`` on 1 and on 4 calibration sweeps of the *same* family;
- **hybrid, other family**: ``dc2 calibrate`` on the 4 calibration sweeps of the *other* family
  (what a user gets with a model calibrated on another probe: uncalibrated for this one);
- **linear motion**: the mean motion of the 4 calibration sweeps (the same data as hybrid, 4),
  and leave-one-out over the test sweeps (the issue's baseline);
- **DC2-Net (bundled)**: the bundled network alone, and the default as it ships
  (``load_estimator(None)``: the network's out-of-plane motion, registration in-plane); with ``--finetune`` also the
  bundled model fine-tuned by ``dc2 calibrate --base`` on the 4 calibration sweeps;

and scored by :func:`dc2core.evaluation.evaluate_sweep` (trajectory metrics and per-DOF
correlations; the masks are not read, so no Dice). The markdown table goes to ``--out`` and
every per-sweep figure to the ``.json`` beside it.

``--band-study`` checks instead the drift band ``dc2 calibrate`` embeds against the test sweeps,
and adds what their drift is made of (:func:`drift_anatomy`): its effective dimension, the band a
Gaussian drift allows without a per-sweep signal, and how the tilt's error follows the sweep's
pivot.

    python -m benchmarks.cross_probe --work cross-probe-work --out cross_probe.md

Small by default (2 families x (4 calibration + 8 test) sweeps of 100-160 frames at 480 x 640):
about 20-30 minutes on a 2-vCPU machine shared with other work.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FAMILIES = ("endocavity", "abdominal")
SEED = 4242  # seeds of this benchmark (calibration: SEED + 10 k, test: SEED + 10 k + 1); nowhere else


def dc2(*args) -> float:
    """Run ``dc2 ARGS`` (this checkout's); return its wall time in seconds."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "dc2core", *map(str, args), "--progress-format", "none"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"dc2 {' '.join(map(str, args))} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def simulate(work: Path, family: str, k: int, args) -> tuple[list[Path], list[Path]]:
    """(calibration sweeps, test sweeps) of one family."""
    out = {}
    for role, n, seed in (("cal", args.calibration, SEED + 10 * k), ("test", args.test, SEED + 10 * k + 1)):
        d = work / f"{family}-{role}"
        dc2("simulate-dataset", "--out", d, "--patients", n, "--seed", seed, "--frames", *args.frames,
            "--height", args.height, "--width", args.width, "--probe-family", family, "--workers", args.workers)
        rows = [line.split(",") for line in (d / "manifest.csv").read_text().splitlines()[1:]]
        out[role] = [d / r[3] for r in rows]
    return out["cal"], out["test"]


def speckle_counts(args) -> list[int]:
    """How many calibration sweeps the speckle-net is calibrated on: 1, --calibration, and --counts."""
    return sorted({1, args.calibration, *(n for n in args.counts if 1 <= n <= args.calibration)})


def read(path):
    from dc2core.io import read_sweep

    return read_sweep(path, masks=None)


def score(estimate, sweep) -> dict:
    from dc2core.evaluation import evaluate_sweep

    return evaluate_sweep(sweep, estimate)


def summarise(rows: list[dict], lin_cal: list[dict], lin_loo: list[dict]) -> dict:
    dr = np.array([r["drift_rate_percent"] for r in rows])
    out = {"drift_rate_mean": float(dr.mean()), "drift_rate_std": float(dr.std(ddof=1)) if len(dr) > 1 else 0.0,
           "drift_rate_median": float(np.median(dr)),
           "final_drift_mean": float(np.mean([r["final_drift_mm"] for r in rows])),
           "beats_linear_cal": int(sum(a["drift_rate_percent"] < b["drift_rate_percent"] for a, b in zip(rows, lin_cal))),
           "beats_linear_loo": int(sum(a["drift_rate_percent"] < b["drift_rate_percent"] for a, b in zip(rows, lin_loo))),
           "n": len(rows)}
    for d in ("tx", "ty", "tz", "ax", "ay", "az"):
        v = np.array([r[f"corr_{d}"] for r in rows], float)
        out[f"corr_{d}"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def run_family(family, other, cal, test, models, args) -> tuple[dict, dict]:
    """Every estimator on the test sweeps of ``family``: ({label: summary}, {label: per-sweep rows})."""
    from dc2core.checkpoint import BUNDLED
    from dc2core.estimators import LinearMotion, RegistrationEstimator, load_estimator

    sweeps = [read(p) for p in test]
    cal_sweeps = [read(p) for p in cal]
    lin = LinearMotion()
    lin.fit(cal_sweeps)
    estimators = {"registration (in-plane only)": RegistrationEstimator()}
    if not args.only_speckle:
        estimators.update({
            f"hybrid, 1 {family} sweep": load_estimator(models[(family, 1)]),
            f"hybrid, {args.calibration} {family} sweeps": load_estimator(models[(family, args.calibration)]),
            f"hybrid, {args.calibration} {other} sweeps (uncalibrated)": load_estimator(models[(other, args.calibration)]),
        })
    estimators[f"linear, {args.calibration} {family} sweeps"] = lin
    if not args.only_speckle:
        estimators["DC2-Net (bundled network alone)"] = load_estimator(BUNDLED)
    estimators["DC2-Net + registration in-plane (bundled default)"] = load_estimator(None)
    if (family, "ft") in models:
        estimators[f"DC2-Net fine-tuned, {args.calibration} {family} sweeps"] = load_estimator(models[(family, "ft")])
    if args.speckle:
        estimators["speckle-net (uncalibrated)"] = load_estimator(args.speckle)
        for n in speckle_counts(args):
            estimators[f"speckle-net, {n} {family} sweep{'s' if n > 1 else ''}"] = load_estimator(
                models[(family, "speckle", n)])
        if (family, "speckle-scale", args.calibration) in models:
            estimators[f"speckle-net, {args.calibration} {family} sweeps, depth scale only (--epochs 0)"] = \
                load_estimator(models[(family, "speckle-scale", args.calibration)])
    rows, seconds = {k: [] for k in estimators}, {k: 0.0 for k in estimators}
    rows["linear, leave-one-out over the test sweeps"] = []
    gaps = 0
    for i, s in enumerate(sweeps):
        blind = s.with_(poses=None)
        for label, est in estimators.items():
            t0 = time.perf_counter()
            p = est.predict(blind).params
            seconds[label] += time.perf_counter() - t0
            rows[label].append({"case": s.name, **score(p, s)})
        loo = LinearMotion()
        loo.fit([x for j, x in enumerate(sweeps) if j != i])
        rows["linear, leave-one-out over the test sweeps"].append({"case": s.name, **score(loo.predict(blind).params, s)})
        gaps += s.n_frames - 1
        print(f"  {family} {s.name}: " + ", ".join(f"{k.split(',')[0]} {v[-1]['drift_rate_percent']:.1f}"
                                                    for k, v in rows.items()), file=sys.stderr, flush=True)
    lin_cal, lin_loo = rows[f"linear, {args.calibration} {family} sweeps"], rows["linear, leave-one-out over the test sweeps"]
    summary = {k: {**summarise(v, lin_cal, lin_loo),
                   "frames_per_s": gaps / seconds[k] if seconds.get(k) and not k.startswith("linear") else None}
               for k, v in rows.items()}
    return summary, rows


def table(results: dict, calib_seconds: dict, args) -> list[str]:
    head = ("| test family | estimator | drift rate (%) mean ± std | median | final drift (mm) | r tX | r tY | r αZ "
            "| r tZ | r αX | r αY | beats linear (cal.) | beats linear (LOO) | frames/s |")
    lines = [head, "|" + "---|" * 14]
    for family, summ in results.items():
        for label, s in summ.items():
            fps = f"{s['frames_per_s']:.0f}" if s.get("frames_per_s") else "-"
            lines.append(
                f"| {family} | {label} | {s['drift_rate_mean']:.1f} ± {s['drift_rate_std']:.1f} | "
                f"{s['drift_rate_median']:.1f} | {s['final_drift_mean']:.1f} | "
                + " | ".join(f"{s['corr_' + d]:.2f}" if np.isfinite(s["corr_" + d]) else "-"
                             for d in ("tx", "ty", "az", "tz", "ax", "ay"))
                + f" | {s['beats_linear_cal']}/{s['n']} | {s['beats_linear_loo']}/{s['n']} | {fps} |")
    lines += ["", "`dc2 calibrate` wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in calib_seconds.items()) + "."]
    return lines


def _rigid_fit(src, dst, w):
    """(R (2, 2), t (2,)) minimising sum w |R src + t - dst|^2 (2-D Kabsch)."""
    ws = w / w.sum()
    ms, md = ws @ src, ws @ dst
    h = ((src - ms) * ws[:, None]).T @ (dst - md)
    th = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return r, md - r @ ms


def _ecc_sweep(s, smooth, field):
    """In-plane motion by OpenCV's ECC (Euclidean, 3 levels, full resolution, masked)."""
    import cv2

    from dc2core.estimators.registration import warp_to_params

    m = cv2.erode(field.astype(np.uint8), np.ones((21, 21), np.uint8))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
    out = []
    for i in range(s.n_frames - 1):
        a, b = (np.asarray(s.frames[k], np.float32) for k in (i, i + 1))
        pa, pb, pm = [a], [b], [m]
        for _ in range(2):
            pa.append(cv2.pyrDown(pa[-1]))
            pb.append(cv2.pyrDown(pb[-1]))
            pm.append(cv2.resize(pm[-1], (pa[-1].shape[1], pa[-1].shape[0]), interpolation=cv2.INTER_NEAREST))
        w = np.eye(2, 3, dtype=np.float32)
        for lv in (2, 1, 0):
            try:
                _, w = cv2.findTransformECC(pb[lv], pa[lv], w, cv2.MOTION_EUCLIDEAN, crit, pm[lv], smooth)
            except cv2.error:
                pass
            if lv:
                w = w.copy()
                w[:, 2] *= 2
        out.append(warp_to_params(w, s.spacing[0]))
    return np.array(out)


def _dis_sweep(s, preset, field):
    """In-plane motion by DIS optical flow and a robust (IRLS) rigid fit over the field."""
    import cv2

    dis = cv2.DISOpticalFlow_create(preset)
    m = cv2.erode(field.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    ii, jj = np.nonzero(m)
    ii, jj = ii[::7], jj[::7]
    q = np.stack([jj, ii], 1).astype(float)
    out = []
    for i in range(s.n_frames - 1):
        flow = dis.calc(s.frames[i], s.frames[i + 1], None)  # a(q) = b(q + flow)
        qb = q + flow[ii, jj]
        w = np.ones(len(q))
        for _ in range(4):  # a(R qb + t) = b(qb)
            r, t = _rigid_fit(qb, q, w)
            w = 1.0 / np.maximum(np.linalg.norm(q - (qb @ r.T + t), axis=1), 0.3)
        out.append([t[0] * s.spacing[0], t[1] * s.spacing[1], np.degrees(np.arctan2(r[1, 0], r[0, 0]))])
    return np.array(out)


def registration_study(paths) -> list[str]:
    """Registration methods side by side on sweeps with square pixels: r of tX, tY, aZ and frames/s."""
    import cv2

    from dc2core.estimators.registration import RegistrationConfig, register_sweep, sweep_field
    from dc2core.geometry import poses_to_params

    cv2.setNumThreads(1)
    sweeps = [read(p) for p in paths]
    methods = {
        "this implementation (full resolution, 3 levels)": lambda s, f: register_sweep(s.frames, s.spacing, f)["params"],
        "the same on a 320-pixel grid": lambda s, f: register_sweep(s.frames, s.spacing, f,
                                                                    RegistrationConfig(max_side=320))["params"],
        "cv2.findTransformECC, full resolution, no smoothing": lambda s, f: _ecc_sweep(s, 1, f),
        "cv2.findTransformECC, full resolution, 5-pixel smoothing": lambda s, f: _ecc_sweep(s, 5, f),
        "DIS flow (fast) + robust rigid fit": lambda s, f: _dis_sweep(s, cv2.DISOPTICAL_FLOW_PRESET_FAST, f),
        "DIS flow (medium) + robust rigid fit": lambda s, f: _dis_sweep(s, cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, f),
    }
    lines = ["| registration (one thread) | r tX | r tY | r αZ | RMS error tX / tY (mm), αZ (deg) | frames/s |",
             "|---|---|---|---|---|---|"]
    for label, fn in methods.items():
        r, err, secs, gaps = [], [], 0.0, 0
        for s in sweeps:
            f = sweep_field(s)
            t0 = time.perf_counter()
            est = fn(s, f)
            secs += time.perf_counter() - t0
            gaps += s.n_frames - 1
            true = poses_to_params(s.poses)[:, [0, 1, 5]]
            r.append([np.corrcoef(true[:, k], est[:, k])[0, 1] for k in range(3)])
            err.append(np.sqrt(np.mean((est - true) ** 2, 0)))
        r, err = np.mean(r, 0), np.mean(err, 0)
        lines.append(f"| {label} | {r[0]:.3f} | {r[1]:.3f} | {r[2]:.3f} | {err[0]:.3f} / {err[1]:.3f}, {err[2]:.3f} | "
                     f"{gaps / secs:.0f} |")
    return lines


def registration_sides(sets, sides=(640, 480, 320)) -> list[str]:
    """The default estimator's drift rate on every test sweep with the registration's working grid
    at each ``max_side`` (the bundled network's out-of-plane motion is the same in every row)."""
    from dc2core.checkpoint import BUNDLED
    from dc2core.estimators import load_estimator
    from dc2core.estimators.registered import INPLANE
    from dc2core.estimators.registration import RegistrationConfig, register_sweep, sweep_field

    net = load_estimator(BUNDLED)
    lines = ["| family | registration max_side (pixels) | drift rate (%) mean | ms per gap (one thread) |",
             "|---|---|---|---|"]
    for family, (_, test) in sets.items():
        sweeps = [read(p) for p in test]
        base = [net.predict(s.with_(poses=None)).params for s in sweeps]
        for side in sides:
            dr, sec, gaps = [], 0.0, 0
            for s, p in zip(sweeps, base):
                t0 = time.perf_counter()
                reg = register_sweep(s.frames, s.spacing, sweep_field(s), RegistrationConfig(max_side=side))
                sec, gaps = sec + time.perf_counter() - t0, gaps + s.n_frames - 1
                q = p.copy()
                q[:, INPLANE] = reg["params"]
                dr.append(score(q, s)["drift_rate_percent"])
            lines.append(f"| {family} | {side} | {np.mean(dr):.2f} | {1000 * sec / gaps:.1f} |")
    return lines


def band_study(work: Path, sets, n: int, speckle=None, records: list | None = None) -> list[str]:
    """The drift band ``dc2 calibrate`` embeds (fitted on its ``n`` sweeps) against each family's
    test sweeps: how often the true final drift of the frame centre lies below the p90 (of the
    hybrid; with ``speckle``, of that speckle-net calibrated by ``--base``). "A constant band" is
    the reference no band can beat without telling sweeps apart: the 90 % quantile of the test
    sweeps' true final drift, over their mean. ``records`` gains one dict per test sweep, with what
    :func:`drift_anatomy` reads."""
    from dc2core.estimators import load_estimator
    from dc2core.estimators.classical import training_params
    from dc2core.uncertainty import _final_centre_drift, find_drift_model, propagate

    lines = ["| family | calibration sweeps | band's conformal factor | true drift below p90 | mean p90 (mm) | "
             "mean true final drift (mm) | p90 / drift | a constant band: p90 / drift | dc2 calibrate (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for family, (cal, test) in sets.items():
        m = work / f"{'speckle' if speckle else 'hybrid'}-{family}-{n}-band.json"
        sec = dc2("calibrate", *cal[:n], "--out", m, "--overwrite", *(("--base", speckle) if speckle else ()))
        est = load_estimator(m)
        band = find_drift_model(est)
        covered, p90s, drifts = [], [], []
        for path in test:
            sw = read(path)
            e = est.predict(sw.with_(poses=None)).params
            true = training_params(sw)
            p90s.append(propagate(e, band, frame_shape=sw.shape, spacing=sw.spacing).final_drift_mm_p90)
            drifts.append(_final_centre_drift(true, e, sw.shape, sw.spacing))
            covered.append(drifts[-1] <= p90s[-1])
            if records is not None:
                records.append({"family": family, "calibration_sweeps": n, "sweep": Path(path).name,
                                "final_drift_mm": drifts[-1], "final_drift_mm_p90": p90s[-1],
                                **sweep_anatomy(path, true, e, sw.shape, sw.spacing)})
        constant = float(np.quantile(drifts, 0.9)) / np.mean(drifts)
        lines.append(f"| {family} | {n} | {band.conformal_factor:.2f} | {sum(covered)}/{len(covered)} | "
                     f"{np.mean(p90s):.2f} | {np.mean(drifts):.2f} | {np.mean(p90s) / np.mean(drifts):.2f} | "
                     f"{constant:.2f} | {sec:.0f} |")
    return lines


def sweep_anatomy(path, true, est, shape, spacing) -> dict:
    """What makes up one test sweep's final drift: its vector (mm, in the first frame's image
    axes), the tilt's relative error (summed error of alpha_X over the summed |alpha_X|), and the
    lever of its tilt, true and estimated (:func:`dc2core.metrics.tilt_lever_mm`: how far above the
    image origin the sweep pivots), with the simulator's ``pivot_mm`` where the sweep's
    sidecar JSON has it."""
    from dc2core.metrics import tilt_lever_mm
    from dc2core.uncertainty import _final_centre_vector

    vec = _final_centre_vector(true, est, shape, spacing)
    side = Path(str(path).replace(".igs.mha", ".json"))
    pivot = json.loads(side.read_text()).get("sweep", {}).get("pivot_mm") if side.is_file() else None
    tilt = float(np.abs(true[:, 3]).sum())
    return {"final_drift_vector_mm": [float(v) for v in vec],
            "tilt_error_relative": float((est - true)[:, 3].sum() / tilt) if tilt > 0 else float("nan"),
            "lever_mm_true": tilt_lever_mm(true), "lever_mm_estimated": tilt_lever_mm(est), "pivot_mm": pivot}


def drift_anatomy(records, n: int) -> list[str]:
    """Per family, what its test sweeps' final drift is made of (from :func:`sweep_anatomy`): the
    drift's effective dimension (:func:`dc2core.uncertainty.effective_dimension`) and the band
    ratio a band without a per-sweep signal of its error reaches if the drift is zero-mean Gaussian
    in that many dimensions (:func:`~dc2core.uncertainty.uninformed_band_ratio`, from ``n``
    calibration sweeps and with the spread known; a drift with a common bias concentrates its
    norm and can do better), and how the tilt's error follows the sweep's pivot, which the
    estimate does not see where its lever barely moves with the true one."""
    from dc2core.uncertainty import effective_dimension, uninformed_band_ratio

    def r(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        ok = np.isfinite(a) & np.isfinite(b)
        return float(np.corrcoef(a[ok], b[ok])[0, 1]) if ok.sum() > 2 and a[ok].std() > 0 and b[ok].std() > 0 \
            else float("nan")

    def span(v):
        return "{:.0f} to {:.0f}".format(*np.nanpercentile(v, [5, 95]))

    lines = ["| family | test sweeps | drift's effective dimension | zero-mean Gaussian drift, a band that tells no "
             f"sweeps apart, from {n} sweeps / spread known: p90 / drift | tilt's relative error, mean +- sd | r(tilt error, pivot) | "
             "true lever (mm), 5-95 % | estimated lever (mm), 5-95 % | r(estimated, true lever) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for family in dict.fromkeys(x["family"] for x in records):
        rs = [x for x in records if x["family"] == family]
        dim = effective_dimension([x["final_drift_vector_mm"] for x in rs])
        te = np.array([x["tilt_error_relative"] for x in rs])
        piv = [np.nan if x.get("pivot_mm") is None else x["pivot_mm"] for x in rs]
        lt, le = [x["lever_mm_true"] for x in rs], [x["lever_mm_estimated"] for x in rs]
        lines.append(f"| {family} | {len(rs)} | {dim:.2f} | {uninformed_band_ratio(n, dim):.2f} / "
                     f"{uninformed_band_ratio(math.inf, dim):.2f} | {100 * np.nanmean(te):+.1f} % +- "
                     f"{100 * np.nanstd(te):.1f} % | {r(te, piv):+.2f} | {span(lt)} | {span(le)} | {r(le, lt):+.2f} |")
    return lines


def machine() -> str:
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    return (f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), Python {platform.python_version()}, "
            f"load average {load} at the end")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="cross-probe-work", help="folder for the sweeps and models (kept; reruns reuse it)")
    ap.add_argument("--out", required=True, help="markdown table to write (per-sweep figures in the .json beside it)")
    ap.add_argument("--families", nargs=2, default=list(FAMILIES), help=f"two probe families (default {FAMILIES})")
    ap.add_argument("--calibration", type=int, default=4, help="calibration sweeps per family (default 4)")
    ap.add_argument("--test", type=int, default=8, help="test sweeps per family (default 8)")
    ap.add_argument("--frames", type=int, nargs=2, default=[100, 160], help="frames per sweep, MIN MAX (default 100 160)")
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--workers", type=int, default=1, help="simulation processes (default 1)")
    ap.add_argument("--finetune", action="store_true", help="also fine-tune the bundled DC2-Net with dc2 calibrate --base")
    ap.add_argument("--speckle", metavar="MODEL.json",
                    help="also the speckle-net estimator of dc2 train-speckle: as trained, and calibrated by "
                         "dc2 calibrate --base MODEL.json on 1 and on --calibration sweeps (fine-tuned, its default), "
                         "and on --calibration sweeps with --epochs 0 (depth scale and statistics only)")
    ap.add_argument("--counts", type=int, nargs="*", default=[], metavar="N",
                    help="with --speckle: also calibrate it on the first N calibration sweeps (N <= --calibration; "
                         "1 and --calibration always)")
    ap.add_argument("--only-speckle", action="store_true",
                    help="with --speckle: skip the hybrid and DC2-Net rows (reuse an earlier run's figures)")
    ap.add_argument("--registration-study", type=int, default=0, metavar="K",
                    help="only compare registration methods on K test sweeps of the first family (after simulating)")
    ap.add_argument("--registration-sides", action="store_true",
                    help="only the default estimator's drift with the registration at 640, 480 and 320 pixels")
    ap.add_argument("--band-study", action="store_true",
                    help="only the drift band dc2 calibrate embeds, checked on the test sweeps (of the speckle-net "
                         "with --speckle)")
    args = ap.parse_args(argv)
    from dc2core.checkpoint import BUNDLED

    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    sets = {f: simulate(work, f, k, args) for k, f in enumerate(args.families)}
    if args.registration_study:
        lines = registration_study(sets[args.families[0]][1][:args.registration_study])
        cmd = "python -m benchmarks.cross_probe " + " ".join(sys.argv[1:] if argv is None else argv)
        lines += ["", f"{args.families[0]} test sweeps, {args.height} x {args.width}. Command: `{cmd}`; {machine()}."]
        Path(args.out).write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
    if args.registration_sides or args.band_study:
        records = []
        lines = registration_sides(sets) if args.registration_sides else band_study(work, sets, args.calibration,
                                                                                    args.speckle, records)
        if records:
            lines += ["", *drift_anatomy(records, args.calibration)]
        cmd = "python -m benchmarks.cross_probe " + " ".join(sys.argv[1:] if argv is None else argv)
        lines += ["", f"Test sweeps, {args.height} x {args.width}. Command: `{cmd}`; {machine()}."]
        Path(args.out).write_text("\n".join(lines) + "\n")
        if records:
            Path(args.out).with_suffix(".json").write_text(json.dumps(records, indent=1))
        print("\n".join(lines))
        return 0
    models, calib_seconds = {}, {}
    for f, (cal, _) in sets.items():
        for n in sorted({1, args.calibration}) if not args.only_speckle else ():
            m = work / f"hybrid-{f}-{n}.json"
            calib_seconds[f"hybrid {f} {n} sweep(s)"] = dc2("calibrate", *cal[:n], "--out", m, "--overwrite")
            models[(f, n)] = m
        if args.speckle:
            for n in speckle_counts(args):
                m = work / f"speckle-{f}-{n}.json"
                calib_seconds[f"speckle-net {f} {n} sweep(s)"] = dc2("calibrate", *cal[:n], "--base", args.speckle,
                                                                      "--out", m, "--overwrite")
                models[(f, "speckle", n)] = m
            m = work / f"speckle-{f}-{args.calibration}-scale.json"
            calib_seconds[f"speckle-net {f} {args.calibration} sweeps, depth scale only"] = dc2(
                "calibrate", *cal[:args.calibration], "--base", args.speckle, "--out", m, "--overwrite", "--epochs", 0)
            models[(f, "speckle-scale", args.calibration)] = m
        if args.finetune:
            m = work / f"dc2net-{f}-{args.calibration}.safetensors"
            calib_seconds[f"DC2-Net fine-tune {f} {args.calibration} sweeps"] = dc2(
                "calibrate", *cal[:args.calibration], "--base", BUNDLED, "--out", m, "--overwrite")
            models[(f, "ft")] = m
    results, per_sweep = {}, {}
    a, b = args.families
    for f, other in ((a, b), (b, a)):
        results[f], per_sweep[f] = run_family(f, other, sets[f][0], sets[f][1], models, args)
    lines = table(results, calib_seconds, args)
    cmd = "python -m benchmarks.cross_probe " + " ".join(sys.argv[1:] if argv is None else argv)
    lines += ["", f"Command: `{cmd}`; {time.perf_counter() - t_start:.0f} s in all on {machine()}."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"summary": results, "per_sweep": per_sweep,
                                                    "calibration_seconds": calib_seconds, "args": vars(args)}, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
