"""How few tracked sweeps of a new probe does fine-tuning the bundled model need? (issue 5)

A probe outside the bundled model's training ranges (3 MHz, 90 mm deep, 90 degree fan, 8 mm
elevation aperture) is simulated for 12 patients: 4 fixed test patients, 1 validation patient
and up to 7 training patients. The bundled model is evaluated on the test patients as it is
(k = 0), then fine-tuned with `dc2 train --init` on k = 1, 3, 6 training sweeps (4 epochs each)
and evaluated again; the linear baseline fitted on the same k sweeps is listed beside it.

    python -m benchmarks.finetune_new_probe --work finetune-work
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

PROBE = ["center_frequency_mhz=3", "depth_mm=90", "fan_angle_deg=90", "elevation_aperture_mm=8",
         "elevation_focus_mm=45"]
KS = (1, 3, 6)


def dc2(*args):
    r = subprocess.run([sys.executable, "-m", "dc2core", *map(str, args), "--progress-format", "none"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"dc2 {' '.join(map(str, args))} failed:\n{r.stderr[-2000:]}")


def subset(data: Path, out: Path, train: list, val: list, test: list):
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "manifest.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["case", "patient", "split", "path", "mask_path"])
        for split, rows in (("train", train), ("val", val), ("test", test)):
            for r in rows:
                w.writerow([r["case"], r["patient"], split, str(data / r["path"]), str(data / r["mask_path"])])


def summary(eval_dir: Path) -> dict:
    s = json.loads((eval_dir / "summary.json").read_text())["summary"]
    return {k: (s[k]["mean"], s[k]["std"]) for k in ("drift_rate_percent", "final_drift_mm", "distance_error_mm", "dice")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="finetune-work")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--freeze-bn", action="store_true",
                    help="fine-tune with [train] freeze_bn = true: the base's BatchNorm statistics kept")
    args = ap.parse_args(argv)
    from dc2core.checkpoint import BUNDLED

    work = Path(args.work)
    data = (work / "data").resolve()
    if not (data / "manifest.csv").exists():
        dc2("simulate-dataset", "--out", data, "--patients", 12, "--seed", 77, "--frames", 80, 120, "--height", 240,
            "--width", 320, "--workers", 2, "--probe", *PROBE)
    rows = list(csv.DictReader(open(data / "manifest.csv")))
    test, val, pool = rows[:4], rows[4:5], rows[5:]
    results = {}
    subset(data, work / "k0", pool[:1], val, test)
    dc2("evaluate", "--model", BUNDLED, "--data", work / "k0", "--split", "test", "--out", work / "eval_k0",
        "--overwrite", "--no-plots")
    results[0] = summary(work / "eval_k0")
    lin = {}
    for k in KS:
        d = work / f"k{k}"
        subset(data, d, pool[:k], val, test)
        tag = "_freeze" if args.freeze_bn else ""
        run = work / f"run_k{k}{tag}"
        extra = []
        if args.freeze_bn:
            (work / "freeze_bn.toml").write_text("[train]\nfreeze_bn = true\n")
            extra = ["--config", work / "freeze_bn.toml"]
        if not (run / "best.safetensors").exists():
            dc2("train", "--data", d, "--init", BUNDLED, "--epochs", args.epochs, "--seed", 0, "--out", run, *extra)
        dc2("evaluate", "--model", run / "best.safetensors", "--data", d, "--split", "test", "--out",
            work / f"eval_k{k}{tag}", "--overwrite", "--no-plots")
        results[k] = summary(work / f"eval_k{k}{tag}")
        dc2("evaluate", "--method", "linear", "--data", d, "--split", "test", "--out", work / f"lin_k{k}",
            "--overwrite", "--no-plots")
        lin[k] = summary(work / f"lin_k{k}")
    print(f"New probe: {' '.join(PROBE)}; 4 test patients; fine-tuning {args.epochs} epochs from the bundled model"
          f"{' (freeze_bn: its BatchNorm statistics kept)' if args.freeze_bn else ''}.\n")
    print("| training sweeps of the new probe | DC2-Net drift rate (%) | final drift (mm) | distance error (mm) "
          "| Dice | linear baseline drift rate (%) |")
    print("|---|---|---|---|---|---|")
    for k, m in results.items():
        lb = f"{lin[k]['drift_rate_percent'][0]:.1f} ± {lin[k]['drift_rate_percent'][1]:.1f}" if k in lin else "-"
        label = "0 (bundled as is)" if k == 0 else str(k)
        print(f"| {label} | {m['drift_rate_percent'][0]:.1f} ± {m['drift_rate_percent'][1]:.1f} | "
              f"{m['final_drift_mm'][0]:.1f} | {m['distance_error_mm'][0]:.2f} | {m['dice'][0]:.3f} | {lb} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
