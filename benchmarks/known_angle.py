"""What a sweep angle known from outside the images buys: `--sweep-angle` on evaluated sweeps.

    python -m benchmarks.known_angle --data DATA --eval [LABEL=]EVAL_DIR ... [--error 0 2 4 6] [--out X.md]

``EVAL_DIR`` is a folder ``dc2 evaluate`` wrote (``cases.json``, ``motion/CASE.csv``); ``DATA`` the
dataset it evaluated. For every sweep the estimate's tilt is scaled as ``dc2 reconstruct
--sweep-angle`` does (:func:`dc2core.geometry.scale_tilt_to_angle`), to the true angle from the
first to the last frame, and to that angle off by each ``--error`` (degrees): half of the sweeps
(every other one, by case name) get ``+error``, the others ``-error``, as a stepper's dial read
that far off or a drifting orientation sensor would give. The table gives the mean drift rate (%)
of each row and error, and on how many sweeps the angle could be applied (it is refused for an
estimate without tilt, or an angle the other rotations alone exceed; those keep their estimate).

Nothing is estimated again: the figures come from the evaluation's files, in seconds.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks.drift_attribution import (SweepGeometry, eval_cases, label_and_dir, label_of, read_motion,
                                         write_outputs)


def angle_case(true, est, *, spacing, frame_shape, errors) -> dict:
    """Drift rate (%) of one sweep as estimated and with its angle given off by each error (signed)."""
    from dc2core.errors import GeometryError
    from dc2core.geometry import integrate, scale_tilt_to_angle, total_angle_deg
    from dc2core.metrics import trajectory_metrics

    t_poses = integrate(true)

    def drift(params):
        return float(trajectory_metrics(t_poses, integrate(params), spacing=spacing,
                                        frame_shape=frame_shape)["drift_rate_percent"])

    angle = total_angle_deg(true)
    out = {"angle_true_deg": angle, "angle_estimated_deg": total_angle_deg(est), "as estimated": drift(est),
           "errors_deg": [float(e) for e in errors], "given": [], "applied": []}
    for e in errors:
        try:
            scaled, _ = scale_tilt_to_angle(est, min(max(angle + e, 0.0), 179.0))
            out["given"].append(drift(scaled))
            out["applied"].append(True)
        except GeometryError:
            out["given"].append(out["as estimated"])
            out["applied"].append(False)
    return out


def known_angle(eval_dir: Path, geometry: SweepGeometry, errors, label: str | None = None) -> dict:
    """Per-sweep figures of one evaluation folder, and the means over its sweeps."""
    rows = []
    for k, case in enumerate(sorted(eval_cases(eval_dir))):
        true, est = read_motion(eval_dir / "motion" / f"{case}.csv")
        spacing, shape = geometry(case)
        sign = 1.0 if k % 2 == 0 else -1.0
        rows.append({"case": case, **angle_case(true, est, spacing=spacing, frame_shape=shape,
                                                errors=[sign * abs(e) for e in errors])})
    mean = {"as estimated": float(np.mean([r["as estimated"] for r in rows]))}
    for j, e in enumerate(errors):  # every row's j-th figure is for +-|errors[j]|
        mean[f"+-{abs(e):g}"] = float(np.mean([r["given"][j] for r in rows]))
        mean[f"applied +-{abs(e):g}"] = int(sum(r["applied"][j] for r in rows))
    return {"label": label or label_of(eval_dir), "eval": str(eval_dir), "n": len(rows), "errors": list(errors),
            "mean": mean, "cases": rows}


def markdown(results: list[dict], data: Path) -> str:
    errors = results[0]["errors"]
    head = ["estimator", "as estimated"] + [("angle exact" if e == 0 else f"angle off by +-{abs(e):g} deg")
                                            for e in errors]
    lines = [f"Mean drift rate (%) over the {results[0]['n']} sweeps of `{data}`, the estimated tilt scaled to the "
             "sweep's true angle (`dc2 reconstruct --sweep-angle`), exact and off by each error (every other sweep "
             "+, the rest -; `python -m benchmarks.known_angle`). In brackets: on how many sweeps the angle could "
             "be applied.", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        m = r["mean"]
        cells = [r["label"], f"{m['as estimated']:.1f}"] + [
            f"{m[f'+-{abs(e):g}']:.1f} ({m[f'applied +-{abs(e):g}']}/{r['n']})" for e in errors]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from dc2core.errors import DC2Error

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="the dataset folder the evaluations ran on (manifest.csv)")
    ap.add_argument("--eval", nargs="+", required=True,
                    help="`dc2 evaluate` output folders, each DIR or LABEL=DIR (default label: the evaluation's)")
    ap.add_argument("--error", nargs="+", type=float, default=[0.0, 2.0, 4.0, 6.0],
                    help="errors of the given angle, degrees (default 0 2 4 6)")
    ap.add_argument("--out", help="markdown file to write (the per-sweep figures in a .json beside it); default stdout")
    args = ap.parse_args(argv)
    try:
        geometry = SweepGeometry(Path(args.data))
        results = [known_angle(d, geometry, args.error, label) for label, d in map(label_and_dir, args.eval)]
    except DC2Error as e:
        print(f"known_angle: error: {e}", file=sys.stderr)
        return 2
    write_outputs(markdown(results, Path(args.data)), results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
