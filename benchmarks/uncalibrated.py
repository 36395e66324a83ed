"""Motion on a probe nobody calibrated: the bundled default, the speckle-net and their blend.

    python -m benchmarks.uncalibrated --work benchmark-work/uncalibrated --out docs/results-uncalibrated.md

A user with a new probe and no tracked sweep of it runs one of the bundled estimators as it is.
This benchmark runs each of them, as ``dc2 reconstruct --model FILE`` loads it, on sweeps of:

- **unseen seeds**: 8 sweeps of the random-probe generator the speckle-net was trained with
  (``benchmarks.speckle_net``'s test set: seed 7500, 480 x 640, 80-130 frames, freehand);
- **endocavity** and **abdominal**: the first ``--test`` sweeps of the two probe families no
  bundled model was trained on (``benchmarks.cross_probe``'s test sets: seeds 4243 and 4253,
  480 x 640, 100-160 frames);
- any folder given with ``--set LABEL=DIR[:SPLIT]`` (e.g. ``data/bundled:test``, the bundled
  model's own 240 x 320 test patients).

Sets missing from ``--work`` are simulated there (``dc2 simulate-dataset``, the recipes above, so
the sweeps are those of the other benchmarks); ``--set`` reuses a folder those wrote. Estimators:
``dc2core/weights/dc2net_small_registered.json`` (the default), ``speckle_net.json`` (uncalibrated)
and ``dc2net_speckle_blend.json`` (their mean; the speckle-net left out of sweeps whose pixels are
coarser than its training range), each against linear motion leave-one-out over the set's sweeps.
A second table re-weights the two members' estimates (the blend's weight on the speckle-net from
0 to 1) without running anything again, to show how much the shipped 0.5 depends on its value.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .cross_probe import SEED, dc2, machine, read, score
from .speckle_net import TEST_SET

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = REPO / "dc2core" / "weights"
ESTIMATORS = {
    "DC2-Net + registration in-plane (bundled default)": WEIGHTS / "dc2net_small_registered.json",
    "speckle-net, uncalibrated": WEIGHTS / "speckle_net.json",
    "blend of the two (dc2net_speckle_blend.json)": WEIGHTS / "dc2net_speckle_blend.json",
}
DEFAULT_KEY, SPECKLE_KEY, BLEND_KEY = ESTIMATORS
WEIGHT_STEPS = (0.0, 0.25, 0.5, 0.75, 1.0)


def recipes(test: int) -> dict:
    """label -> (folder name, dc2 simulate-dataset arguments)."""
    name, n, seed, extra = TEST_SET
    out = {"unseen seeds": (name, ["--patients", n, "--seed", seed, "--frames", 80, 130, *extra])}
    for k, family in enumerate(("endocavity", "abdominal")):
        out[family] = (f"{family}-test", ["--patients", test, "--seed", SEED + 10 * k + 1, "--frames", 100, 160,
                                          "--probe-family", family])
    return out


def set_paths(d: Path, split: str | None) -> list[Path]:
    from dc2core.io.manifest import read_manifest

    rows = read_manifest(d)
    return [Path(r["path"]) for r in rows if split is None or r.get("split") == split]


def linear_loo(sweeps) -> list[dict]:
    from dc2core.estimators import LinearMotion

    out = []
    for i, s in enumerate(sweeps):
        lin = LinearMotion()
        lin.fit([x for j, x in enumerate(sweeps) if j != i])
        out.append(score(lin.predict(s.with_(poses=None)).params, s))
    return out


def band_p90(estimator, est, sweep) -> float | None:
    """The estimator's drift band's p90 (mm) for this estimate, or None without a band."""
    from dc2core.uncertainty import find_drift_model, propagate

    band = find_drift_model(estimator, est, sweep.spacing)
    if band is None:
        return None
    return float(propagate(est.params, band, frame_shape=sweep.shape, spacing=sweep.spacing).final_drift_mm_p90)


def run_set(label: str, paths: list[Path], estimators: dict) -> dict:
    sweeps = [read(p) for p in paths]
    rows = {k: [] for k in estimators}
    params = {k: [] for k in estimators}
    secs = dict.fromkeys(estimators, 0.0)
    used = []
    for s in sweeps:
        blind = s.with_(poses=None)
        for k, e in estimators.items():
            t0 = time.perf_counter()
            est = e.predict(blind)
            secs[k] += time.perf_counter() - t0
            rows[k].append({"case": s.name, **score(est.params, s), "final_drift_mm_p90": band_p90(e, est, s)})
            params[k].append(est.params)
            if k == BLEND_KEY:
                used.append([m["used"] for m in est.details["members"]])
        print(f"  {label} {s.name}: " + ", ".join(f"{k.split(' ')[0]} {v[-1]['drift_rate_percent']:.1f}"
                                                 for k, v in rows.items()), file=sys.stderr, flush=True)
    lin = linear_loo(sweeps)
    gaps = sum(s.n_frames - 1 for s in sweeps)
    summary = {}
    for k, r in {**rows, "linear, leave-one-out over the set's sweeps": lin}.items():
        dr = np.array([x["drift_rate_percent"] for x in r])
        summary[k] = {"drift_rate_mean": float(dr.mean()), "drift_rate_std": float(dr.std(ddof=1)) if len(dr) > 1 else 0.0,
                      "drift_rate_median": float(np.median(dr)),
                      "final_drift_mean": float(np.mean([x["final_drift_mm"] for x in r])),
                      "beats_linear_loo": int(sum(a["drift_rate_percent"] < b["drift_rate_percent"] for a, b in zip(r, lin))),
                      "n": len(r), "frames_per_s": gaps / secs[k] if k in secs and secs[k] > 0 else None}
        p90 = [x.get("final_drift_mm_p90") for x in r]
        if p90 and all(v is not None for v in p90):
            drift = np.array([x["final_drift_centre_mm"] for x in r])
            summary[k].update(band_covered=int((drift <= np.array(p90)).sum()),
                              band_ratio=float(np.mean(p90) / drift.mean()))
    if used:
        summary[BLEND_KEY]["speckle_used"] = int(sum(u[1] for u in used))
    sens = {}
    if DEFAULT_KEY in params and SPECKLE_KEY in params:
        for w in WEIGHT_STEPS:
            dr = []
            for s, a, b, u in zip(sweeps, params[DEFAULT_KEY], params[SPECKLE_KEY], used or [[True, True]] * len(sweeps)):
                ww = w if u[1] else 0.0  # the speckle-net left out where the blend leaves it out
                dr.append(score((1 - ww) * a + ww * b, s)["drift_rate_percent"])
            sens[w] = float(np.mean(dr))
    return {"summary": summary, "weights": sens, "per_sweep": {**rows, "linear (LOO)": lin},
            "spacing_mm": [float(s.spacing[0]) for s in sweeps], "frames": [s.shape for s in sweeps]}


def report(results: dict, elapsed: float) -> str:
    lines = ["# Motion on a probe nobody calibrated: the default, the speckle-net and their blend", "",
             f"Written by `python -m benchmarks.uncalibrated` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"{elapsed / 60:.1f} min). Machine: {machine()}. No model saw these sweeps, and no estimator was "
             "calibrated on their probe (module docstring: the sets and their seeds).", "",
             "Drift rate (%, mean ± std over the sweeps, median), mean final drift (mm), sweeps on which the "
             "estimator beats linear motion fitted on the set's other sweeps, the estimator's frames/s "
             "(`predict` in this process), and how its bundled drift band (dc2core/weights/*.uncertainty.json; "
             "the speckle-net has none uncalibrated) did: the sweeps whose true final drift lies below its "
             "p90, and mean p90 / mean true final drift (issue #16's targets: 85-95 %, at most 2x):", ""]
    for label, r in results.items():
        sp = r["spacing_mm"]
        h, w = r["frames"][0]
        lines += [f"## {label} ({len(sp)} sweeps, {h} x {w}, pixels {min(sp):.3f}-{max(sp):.3f} mm)", "",
                  "| estimator | drift rate (%) | median | final drift (mm) | better than linear (LOO) | frames/s "
                  "| drift band: sweeps covered, mean p90 / mean drift |",
                  "|---|---|---|---|---|---|---|"]
        for k, s in r["summary"].items():
            fps = f"{s['frames_per_s']:.0f}" if s.get("frames_per_s") else "-"
            extra = f" (speckle-net used on {s['speckle_used']}/{s['n']})" if "speckle_used" in s else ""
            band = f"{s['band_covered']}/{s['n']}, {s['band_ratio']:.2f}x" if "band_covered" in s else "-"
            lines.append(f"| {k}{extra} | {s['drift_rate_mean']:.1f} ± {s['drift_rate_std']:.1f} | "
                         f"{s['drift_rate_median']:.1f} | {s['final_drift_mean']:.1f} | {s['beats_linear_loo']}/{s['n']} "
                         f"| {fps} | {band} |")
        lines.append("")
    sets = [k for k, r in results.items() if r["weights"]]
    if sets:
        lines += ["## The blend's weight on the speckle-net", "",
                  "Mean drift rate (%) of `(1 - w) * default + w * speckle-net` per gap, from the two estimates "
                  "above (no new run; the speckle-net left out where the blend leaves it out). The bundled blend "
                  "uses w = 0.5, the plain mean, which was not tuned on these sweeps' figures but was chosen "
                  "after seeing that each member fails on one of the two unseen families.", "",
                  "| w | " + " | ".join(sets) + " |", "|---|" + "---|" * len(sets)]
        for w in WEIGHT_STEPS:
            lines.append(f"| {w:.2f} | " + " | ".join(f"{results[k]['weights'][w]:.1f}" for k in sets) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="benchmark-work/uncalibrated", help="folder for the simulated sets (kept)")
    ap.add_argument("--out", required=True, help="markdown report (per-sweep figures in the .json beside it)")
    ap.add_argument("--test", type=int, default=8, help="test sweeps per unseen probe family (default 8)")
    ap.add_argument("--set", action="append", default=[], metavar="LABEL=DIR[:SPLIT]",
                    help="a set of tracked sweeps (a folder with manifest.csv); a default set's label reuses DIR "
                         "instead of simulating it (e.g. 'endocavity=cross-probe-work/endocavity-test')")
    ap.add_argument("--only-sets", action="store_true", help="only the --set folders, not the default sets")
    ap.add_argument("--workers", type=int, default=2, help="simulation processes (default 2)")
    args = ap.parse_args(argv)
    from dc2core.estimators import load_estimator

    work = Path(args.work)
    given = {}
    for s in args.set:
        label, sep, rest = s.partition("=")
        if not sep or not label or not rest:
            ap.error(f"--set wants LABEL=DIR[:SPLIT], got {s!r}")
        d, _, split = rest.partition(":")
        if not (Path(d) / "manifest.csv").is_file():
            ap.error(f"--set {label}: no manifest.csv in {d}")
        given[label] = (Path(d), split or None)
    sets = {}
    if not args.only_sets:
        for label, (name, sim) in recipes(args.test).items():
            if label in given:
                continue
            d = work / name
            if not (d / "manifest.csv").is_file():
                dc2("simulate-dataset", "--out", d, *sim, "--height", 480, "--width", 640, "--workers", args.workers)
            sets[label] = (d, None)
    sets.update(given)
    t0 = time.perf_counter()
    estimators = {k: load_estimator(p) for k, p in ESTIMATORS.items()}
    results = {}
    for label, (d, split) in sets.items():
        paths = set_paths(d, split)
        if label in recipes(args.test) and label != "unseen seeds":
            paths = paths[:args.test]
        results[label] = run_set(label, paths, estimators)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report(results, time.perf_counter() - t0) + "\n")
    out.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
