"""The speckle-net estimator's benchmark (issue #13, parts 2 and 5): its data, its training, the
test on unseen seeds of the training generator, the ablations, and the cross-probe table.

    python -m benchmarks.speckle_net --work benchmark-work/speckle --out docs/results-speckle.md

Steps (each skipped when its output is already in ``--work``, so a rerun reuses them):

1. **Data** (``dc2 simulate-dataset``, 480 x 640, 80-130 frames): 16 patients of the random-probe
   generator with freehand sweeps (seed 7100), 8 with fan sweeps and one long reversal (7200), 6
   of the ``microconvex`` family (7300), 6 of ``wide-lens`` with fan sweeps and a reversal (7400);
   the test set: 8 patients of the random-probe generator, freehand (7500, used nowhere else).
   The ``endocavity`` and ``abdominal`` families are never trained on: they are the cross-probe
   test (``benchmarks.cross_probe``'s sweeps and seeds).
2. **Training**: ``dc2 train-speckle`` on the four training sets (8 epochs, at most 30 frame pairs
   per separation > 1 and sweep).
3. **Unseen seeds**: every test sweep by the speckle-net as trained, the bundled default (DC2-Net
   with registration in-plane), registration alone, and linear motion leave-one-out.
4. **Ablations** (``--ablation LABEL=MODEL.json``, models trained by ``dc2 train-speckle`` with
   one part removed, on the same data): the unseen-seed test and both cross-probe families,
   uncalibrated and calibrated on 4 sweeps.
5. **Cross-probe**: ``benchmarks.cross_probe --speckle MODEL`` (its table: uncalibrated, calibrated
   on 1 and 4 sweeps, fine-tuned, beside the hybrid, DC2-Net and linear motion).

Studies that replace steps 3-5 (``--end-study``, ``--turn-study``): the turn test's end-forwards
rule, and the frame-by-frame turn test against the whole-sequence one (:func:`turn_study`).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .cross_probe import FAMILIES, dc2, machine, read, score, simulate, summarise

TRAIN_SETS = (  # (folder, patients, seed, extra simulate-dataset arguments)
    ("rand-free", 16, 7100, ()),
    ("rand-fan", 8, 7200, ("--motion", "fan", "--reversals", "1")),
    ("micro", 6, 7300, ("--probe-family", "microconvex")),
    ("wide", 6, 7400, ("--probe-family", "wide-lens", "--motion", "fan", "--reversals", "1")),
)
TEST_SET = ("rand-test", 8, 7500, ())


def make_data(work: Path, workers: int) -> dict:
    out = {}
    for name, n, seed, extra in (*TRAIN_SETS, TEST_SET):
        d = work / "data" / name
        if not (d / "manifest.csv").is_file():
            dc2("simulate-dataset", "--out", d, "--patients", n, "--seed", seed, "--frames", 80, 130,
                "--height", 480, "--width", 640, "--workers", workers, *extra)
        out[name] = d
    return out


def test_paths(d: Path) -> list[Path]:
    from dc2core.io.manifest import read_manifest

    return [Path(r["path"]) for r in read_manifest(d)]


def unseen_seeds(model: Path, paths) -> tuple[list[str], dict]:
    """Table: the speckle-net, the default, registration alone, linear leave-one-out."""
    from dc2core.estimators import LinearMotion, RegistrationEstimator, load_estimator

    sweeps = [read(p) for p in paths]
    ests = {"speckle-net (as trained, uncalibrated)": load_estimator(model),
            "DC2-Net + registration in-plane (bundled default)": load_estimator(None),
            "registration (in-plane only)": RegistrationEstimator()}
    rows = {k: [] for k in ests}
    rows["linear, leave-one-out over the test sweeps"] = []
    secs = {k: 0.0 for k in ests}
    gaps = 0
    for i, s in enumerate(sweeps):
        blind = s.with_(poses=None)
        for k, e in ests.items():
            t0 = time.perf_counter()
            p = e.predict(blind).params
            secs[k] += time.perf_counter() - t0
            rows[k].append({"case": s.name, **score(p, s)})
        lin = LinearMotion()
        lin.fit([x for j, x in enumerate(sweeps) if j != i])
        rows["linear, leave-one-out over the test sweeps"].append({"case": s.name, **score(lin.predict(blind).params, s)})
        gaps += s.n_frames - 1
        print(f"  unseen {s.name}: " + ", ".join(f"{k.split(' ')[0]} {v[-1]['drift_rate_percent']:.1f}"
                                                for k, v in rows.items()), file=sys.stderr, flush=True)
    loo = rows["linear, leave-one-out over the test sweeps"]
    summ = {k: {**summarise(v, loo, loo), "frames_per_s": gaps / secs[k] if k in secs else None} for k, v in rows.items()}
    lines = ["| estimator | drift rate (%) mean ± std | median | final drift (mm) | r tX | r tY | r αZ | r tZ | r αX "
             "| r αY | better than linear (LOO) | frames/s |", "|" + "---|" * 12]
    for k, s in summ.items():
        fps = f"{s['frames_per_s']:.0f}" if s.get("frames_per_s") else "-"
        corr = " | ".join(f"{s['corr_' + d]:.2f}" if np.isfinite(s["corr_" + d]) else "-"
                          for d in ("tx", "ty", "az", "tz", "ax", "ay"))
        lines.append(f"| {k} | {s['drift_rate_mean']:.1f} ± {s['drift_rate_std']:.1f} | {s['drift_rate_median']:.1f} | "
                     f"{s['final_drift_mean']:.1f} | {corr} | {s['beats_linear_loo']}/{s['n']} | {fps} |")
    return lines, {"summary": summ, "per_sweep": rows}


def ablations(models: dict, test, families: dict, n_cal: int) -> tuple[list[str], dict]:
    """Mean drift rate of each model on the unseen-seed test and on the cross-probe families,
    uncalibrated and after calibration (depth scale and statistics) on ``n_cal`` sweeps."""
    from dc2core.estimators import load_estimator
    from dc2core.training.speckle import calibrate_speckle

    tests = {"unseen seeds": [read(p) for p in test]}
    cals = {}
    for f, (cal, tst) in families.items():
        tests[f] = [read(p) for p in tst]
        cals[f] = [read(p) for p in cal[:n_cal]]
    head = ["unseen seeds"] + [f"{f} {kind}" for f in families for kind in ("uncalibrated", f"{n_cal} sweeps")]
    lines = ["| model | " + " | ".join(head) + " | r tZ / αX / αY (unseen seeds) |", "|" + "---|" * (len(head) + 2)]
    out = {}
    for label, path in models.items():
        base = load_estimator(path)
        res = {}
        for name, sw in tests.items():
            variants = [("uncalibrated", base)] if name == "unseen seeds" else \
                [("uncalibrated", base), (f"{n_cal} sweeps", calibrate_speckle(base.copy(), cals[name])[0])]
            for kind, est in variants:
                rows = [score(est.predict(s.with_(poses=None)).params, s) for s in sw]
                key = name if name == "unseen seeds" else f"{name} {kind}"
                res[key] = {"drift_rate_mean": float(np.mean([r["drift_rate_percent"] for r in rows])),
                            **{f"corr_{d}": float(np.nanmean([r[f"corr_{d}"] for r in rows])) for d in ("tz", "ax", "ay")}}
        out[label] = res
        u = res["unseen seeds"]
        lines.append(f"| {label} | " + " | ".join(f"{res[h]['drift_rate_mean']:.1f}" for h in head)
                     + f" | {u['corr_tz']:.2f} / {u['corr_ax']:.2f} / {u['corr_ay']:.2f} |")
        print(f"  ablation {label}: " + ", ".join(f"{h} {res[h]['drift_rate_mean']:.1f}" for h in head),
              file=sys.stderr, flush=True)
    return lines, out


def end_study(model: Path, data: dict) -> list[str]:
    """The turn test with and without the end-forwards rule, on the training sets whose sweeps have
    a long reversal (``rand-fan``, ``wide``): where the rule was chosen, not the test sweeps."""
    from dc2core.estimators import load_estimator

    est = load_estimator(model)
    lines = ["| set | sweeps | drift rate (%), free end | drift rate (%), ends forwards |", "|---|---|---|---|"]
    for name in ("rand-fan", "wide"):
        free, ends = [], []
        for p in test_paths(data[name]):
            s = read(p)
            meas = est.measure(s.with_(poses=None))
            for flag, out in ((False, free), (True, ends)):
                est.ends_forwards = flag
                out.append(score(est.predict(s.with_(poses=None), measured=meas).params, s)["drift_rate_percent"])
        lines.append(f"| {name} | {len(free)} | {np.mean(free):.1f} | {np.mean(ends):.1f} |")
    return lines


def turn_study(model: Path, data: dict, families: dict) -> list[str]:
    """The turn test frame by frame (``turn_model = "local"``) against the whole direction
    sequence (``"sequence"``, ending going back costing ``END_TURNS`` turns), and the sequence
    test with ending going back forbidden (an infinite cost, the frame-by-frame test's rule),
    every sweep measured once per model. Where the choice was made (dev): the training sets with
    reversals (``rand-fan``, ``wide``) and each cross-probe family's calibration sweeps (the
    model calibrated on them: depth scale and statistics, no fine-tuning). Then the test
    sweeps: the unseen seeds, and each family's test sweeps with that model and with the model
    ``dc2 calibrate`` makes by default (fine-tuned 4 epochs on the calibration sweeps)."""
    from dc2core.estimators import load_estimator
    from dc2core.estimators import speckle_net as sn
    from dc2core.training.speckle import calibrate_speckle

    base = load_estimator(model)
    sets = [("dev", name, base, test_paths(data[name])) for name in ("rand-fan", "wide")]
    tests = [("test", "rand-test (unseen seeds)", base, test_paths(data["rand-test"]))]
    for f, (cal, tst) in families.items():
        cal_sweeps = [read(p) for p in cal]
        est = calibrate_speckle(base.copy(), cal_sweeps)[0]
        tuned = calibrate_speckle(base.copy(), cal_sweeps, epochs=4)[0]
        sets.append(("dev", f"{f} calibration sweeps ({len(cal)}, calibrated on them)", est, cal))
        tests.append(("test", f"{f} test sweeps (calibrated on its {len(cal)} calibration sweeps)", est, tst))
        tests.append(("test", f"{f} test sweeps (the same, fine-tuned 4 epochs: dc2 calibrate's default)", tuned, tst))
    variants = (("local", "local", sn.END_TURNS), ("sequence", "sequence", sn.END_TURNS),
                ("sequence, ending back forbidden", "sequence", float("inf")))
    lines = ["| role | set | sweeps | drift rate (%), local | drift rate (%), sequence | sequence better / worse "
             "(by > 1 point) | sequence, ending back forbidden: mean / worst sweep |", "|---|---|---|---|---|---|---|"]
    kept = sn.END_TURNS
    try:
        for role, name, est, paths in sets + tests:
            rows = {label: [] for label, _, _ in variants}
            for p in paths:
                s = read(p)
                blind = s.with_(poses=None)
                meas = est.measure(blind)
                for label, tm, end in variants:
                    e = est.copy()
                    e.turn_model = tm
                    sn.END_TURNS = end
                    rows[label].append(score(e.predict(blind, measured=meas).params, s)["drift_rate_percent"])
            a, b, c = (np.array(rows[label]) for label, _, _ in variants)
            lines.append(f"| {role} | {name} | {len(a)} | {a.mean():.1f} | {b.mean():.1f} | "
                         f"{int((b < a - 1).sum())} / {int((b > a + 1).sum())} | {c.mean():.1f} / {c.max():.1f} |")
            print("  turn study " + lines[-1], file=sys.stderr, flush=True)
    finally:
        sn.END_TURNS = kept
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="benchmark-work/speckle", help="data, models and intermediate files (kept)")
    ap.add_argument("--out", required=True, help="markdown file to write (figures also in the .json beside it)")
    ap.add_argument("--model", help="a trained speckle-net MODEL.json (default: train one in --work)")
    ap.add_argument("--ablation", nargs="*", default=[], metavar="LABEL=MODEL.json",
                    help="models for the ablation table (the first is usually the full model on the same data)")
    ap.add_argument("--cross-probe-work", default=None,
                    help="benchmarks.cross_probe's --work (default WORK/cross-probe; its sweeps are reused)")
    ap.add_argument("--skip-cross-probe", action="store_true", help="leave out step 5")
    ap.add_argument("--train-only", action="store_true", help="only steps 1 and 2 (make weights-speckle)")
    ap.add_argument("--end-study", action="store_true",
                    help="only the turn test's end-forwards rule on the training sets with reversals")
    ap.add_argument("--turn-study", action="store_true",
                    help="only the turn test, frame by frame against the whole sequence, on dev and test sweeps")
    ap.add_argument("--calibration", type=int, default=4,
                    help="calibration sweeps per cross-probe family (as benchmarks.cross_probe's; default 4)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data = make_data(work, args.workers)
    model = Path(args.model) if args.model else work / "speckle-net" / "speckle.json"
    if not model.is_file():
        # the four folders are made only to train on (the test sweeps are TEST_SET's): their test rows train too,
        # as they did for the shipped model (dc2 train-speckle before --train-splits trained every row but val)
        dc2("train-speckle", "--data", *(data[n] for n, *_ in TRAIN_SETS), "--train-splits", "train", "test",
            "--out", model, "--epochs", 8, "--max-starts", 30, "--overwrite")
    if args.train_only:
        print(model)
        return 0
    if args.end_study:
        lines = end_study(model, data) + ["", f"Model `{model}`; {machine()}."]
        Path(args.out).write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
    xp = Path(args.cross_probe_work) if args.cross_probe_work else work / "cross-probe"
    cp_args = argparse.Namespace(calibration=args.calibration, test=8, frames=[100, 160], height=480, width=640,
                                 workers=args.workers)
    families = {f: simulate(xp, f, k, cp_args) for k, f in enumerate(FAMILIES)}
    if args.turn_study:
        lines = turn_study(model, data, families) + ["", f"Model `{model}`; {machine()}."]
        Path(args.out).write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
    cmd = "python -m benchmarks.speckle_net " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [f"Written by `{cmd}`.", "", f"Model: `{model}`.", "", "### Unseen seeds of the training generator", ""]
    tbl, unseen = unseen_seeds(model, test_paths(data["rand-test"]))
    lines += tbl
    results = {"unseen": unseen}
    if args.ablation:
        models = dict(a.split("=", 1) for a in args.ablation)
        tbl, results["ablations"] = ablations(models, test_paths(data["rand-test"]), families, args.calibration)
        lines += ["", "### Ablations (mean drift rate %)", ""] + tbl
    if not args.skip_cross_probe:
        from . import cross_probe

        md = work / "cross_probe.md"
        cross_probe.main(["--work", str(xp), "--out", str(md), "--speckle", str(model), "--workers", str(args.workers),
                          "--calibration", str(args.calibration)])
        lines += ["", "### Cross-probe", ""] + md.read_text().splitlines()
    lines += ["", f"{time.perf_counter() - t0:.0f} s in all on {machine()}."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(results, indent=1, default=float))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
