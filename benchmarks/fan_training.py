"""Does training the bundled network on fan sweeps too help an unseen probe's fan sweeps? (issue 13)

The experiment of docs/results.md, "Training with fan sweeps": the bundled model's data
(``make weights``: 48 patients, seed 2023) plus 16 patients of fan sweeps (rocked about the
probe's head; 8 without and 8 with a long reversal, seeds 2024 and 2025), all of the latter in
the training split, so validation and test stay the bundled model's. The network is trained as
``make weights`` trains it, wrapped with registration in-plane as the default estimator is
(``{"kind": "registered", ...}``), and evaluated with ``dc2 evaluate`` on the bundled test split,
and, when they exist, on the sets of ``benchmarks.uncertainty`` (``--uncertainty-work``) and the
test sweeps of ``benchmarks.cross_probe`` (``--cross-probe-work``).

    python -m benchmarks.fan_training --work benchmark-work/fan-training \\
        --uncertainty-work benchmark-work/uncertainty --cross-probe-work cross-probe-work

About 35 minutes on a 2-vCPU machine (simulation 4 min, training 21 min, evaluation 6 min).
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

GEOMETRY = ["--frames", "80", "140", "--height", "240", "--width", "320", "--workers", "2"]
SETS = {"bundled": ["--patients", "48", "--seed", "2023"],
        "fan0": ["--patients", "8", "--seed", "2024", "--motion", "fan", "--reversals", "0"],
        "fan1": ["--patients", "8", "--seed", "2025", "--motion", "fan", "--reversals", "1"]}
REPO = Path(__file__).resolve().parents[1]


def dc2(*args) -> None:
    r = subprocess.run([sys.executable, "-m", "dc2core", *map(str, args), "--progress-format", "none"])
    if r.returncode != 0:
        raise SystemExit(f"dc2 {args[0]} failed ({r.returncode})")


def merged_manifest(work: Path) -> Path:
    """One manifest: the bundled data as it is, every fan case in the training split."""
    rows = []
    for name in SETS:
        d = work / name
        for r in csv.DictReader(open(d / "manifest.csv", newline="")):
            r = {k: r.get(k, "") for k in ("case", "patient", "split", "path", "mask_path")}
            r["path"] = str((d / r["path"]).resolve())
            r["mask_path"] = str((d / r["mask_path"]).resolve()) if r["mask_path"] else ""
            if name != "bundled":
                r.update(split="train", patient=f"{name}-{r['patient']}", case=f"{name}-{r['case']}")
            rows.append(r)
    out = work / "merged"
    out.mkdir(exist_ok=True)
    with open(out / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return out


def cross_probe(model, work: Path) -> dict:
    from dc2core.estimators import load_estimator
    from dc2core.evaluation import evaluate_sweep
    from dc2core.io import read_sweep

    est, out = load_estimator(model), {}
    for family in ("endocavity", "abdominal"):
        paths = sorted(glob.glob(str(work / f"{family}-test" / "p*_s00.igs.mha")))
        if paths:
            out[family] = float(np.mean([evaluate_sweep(s, est.predict(s.with_(poses=None)).params)["drift_rate_percent"]
                                         for s in (read_sweep(p, masks=None) for p in paths)]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="benchmark-work/fan-training")
    ap.add_argument("--uncertainty-work", default=None, help="benchmarks.uncertainty's work folder (its test sets)")
    ap.add_argument("--cross-probe-work", default=None, help="benchmarks.cross_probe's work folder (its test sweeps)")
    args = ap.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    for name, extra in SETS.items():
        if not (work / name / "manifest.csv").exists():
            dc2("simulate-dataset", "--out", work / name, "--sweeps-per-patient", 1, *extra, *GEOMETRY)
    data = merged_manifest(work)
    run = work / "run"
    if not (run / "best.safetensors").exists():
        dc2("train", "--data", data, "--preset", "small", "--config", REPO / "dc2core/weights/dc2net_small.toml",
            "--epochs", 16, "--seed", 0, "--out", run)
    models = {"trained with fan sweeps": work / "registered.json",
              "shipped default": REPO / "dc2core/weights/dc2net_small_registered.json"}
    models["trained with fan sweeps"].write_text(json.dumps(
        {"kind": "registered", "base": str((run / "best.safetensors").resolve()), "registration": {"max_side": 320}}))
    sets = {"bundled test split": (data, "test")}
    if args.uncertainty_work:
        for name in ("test", "one-probe"):
            sets[f"benchmarks.uncertainty {name}"] = (Path(args.uncertainty_work) / f"{name}-eval", "test")
    lines = ["| estimator | " + " | ".join(sets) + (" | cross-probe endocavity | cross-probe abdominal |"
                                                     if args.cross_probe_work else " |"),
             "|---|" + "---|" * (len(sets) + (2 if args.cross_probe_work else 0))]
    for label, model in models.items():
        cells = []
        for k, (d, split) in enumerate(sets.values()):
            out = work / f"eval-{model.stem}-{k}"
            dc2("evaluate", "--model", model, "--data", d, "--split", split, "--out", out, "--overwrite", "--no-plots")
            cells.append(f"{json.loads((out / 'summary.json').read_text())['summary']['drift_rate_percent']['mean']:.1f}")
        if args.cross_probe_work:
            cp = cross_probe(model, Path(args.cross_probe_work))
            cells += [f"{cp.get(f, float('nan')):.1f}" for f in ("endocavity", "abdominal")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
