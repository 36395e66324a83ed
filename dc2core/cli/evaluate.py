"""dc2 evaluate: a motion model or a non-learned baseline against the tracked test sweeps of a dataset.

Output folder::

    cases.csv, cases.json     one row per test case (every metric of docs/evaluation.md)
    summary.csv, summary.json mean, std and n of every metric; summary.json also holds the
                              per-case rows, the per-DOF correlations and the run's settings
    motion/<case>.csv         true and predicted (T-1, 6) inter-frame motion, mm/deg
    baseline.json             the fitted baseline (for --method)
    plots/<case>_trajectory.png, plots/<case>_motion.png, plots/summary.png
"""
from __future__ import annotations

NAME = "evaluate"
HELP = "measure a motion model or a baseline (linear, decorrelation) on the test cases of a dataset"
DESCRIPTION = (
    "Estimate the motion of every tracked test sweep of a dataset (manifest.csv with columns case, "
    "patient, split, path, mask_path) with a DC2 checkpoint (--model) or a non-learned baseline fitted "
    "on the dataset's training split (--method linear|decorrelation), anchor the estimate at the first "
    "tracked pose, and write the paper's metrics (distance error, frame error, final drift, drift rate, "
    "prostate Dice and volume error), the TUS-REC pixel errors and per-DOF correlations, per case and "
    "summarised, with plots."
)

DOF = ("tx", "ty", "tz", "ax", "ay", "az")


def configure(p):
    from ..progress import add_progress_argument

    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="motion model checkpoint to evaluate")
    src.add_argument("--method", choices=["linear", "decorrelation"], help="non-learned baseline, fitted on split=train")
    p.add_argument("--data", required=True, help="dataset folder holding manifest.csv")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--label", default=None, help="method name written in the results (default from --model/--method)")
    p.add_argument("--stride", type=int, default=1, help="sliding-window stride for --model (default 1)")
    p.add_argument("--batch-size", type=int, default=16, help="windows per network batch")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--voxel", type=float, default=None, help="voxel size (mm) of the Dice grid (default: mean pixel spacing)")
    p.add_argument("--pixel-step", type=int, default=4, help="pixel subsampling of the TUS-REC GPE/LPE (default 4)")
    p.add_argument("--max-cases", type=int, default=None, help="evaluate at most this many cases (smoke runs)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_progress_argument(p)


# -- dataset ----------------------------------------------------------------------------

def read_manifest(data_dir) -> list[dict]:
    """The dataset manifest (one reader for training and evaluation: dc2core.io.manifest)."""
    from ..io.manifest import read_manifest as _read

    return _read(data_dir)


def load_case(row: dict):
    """The tracked sweep of one manifest row (masks from ``mask_path``, else found beside the sweep)."""
    from ..io import read_sweep

    sweep = read_sweep(row["path"], masks=row["mask_path"] if row.get("mask_path") else "auto")
    sweep.require_poses(why="evaluation")
    return sweep


def split_rows(rows: list[dict], split: str, data_dir) -> list[dict]:
    from ..errors import DC2Error

    sel = [r for r in rows if r["split"] == split]
    if not sel:
        have = sorted({r["split"] for r in rows})
        raise DC2Error(f"the manifest has no case in split {split!r} (splits: {', '.join(have) or 'none'})",
                       path=f"{data_dir}/manifest.csv")
    return sel


# -- one case ------------------------------------------------------------------------------

def field_roi(sweep):
    """(row0, col0, row1, col1) bounding box of the imaging field, or None (full frame)."""
    import numpy as np

    if sweep.field is None or not sweep.field.any():
        return None
    rows, cols = np.nonzero(sweep.field)
    return int(rows.min()), int(cols.min()), int(rows.max()) + 1, int(cols.max()) + 1


def evaluate_case(sweep, pred_params, *, voxel=None, pixel_step: int = 4) -> dict:
    """Every metric of one tracked sweep given its predicted (T-1, 6) motion [mm, deg].

    The prediction is anchored at the first true pose. The ROI of the corner-point metrics is the
    bounding box of ``sweep.field`` (the imaging fan) when known, else the full frame. With masks,
    both trajectories pose them on one grid holding both (``compound_masks``), giving Dice and
    the volume error.
    """
    import numpy as np

    from ..geometry import integrate, poses_to_params
    from ..metrics import motion_correlation, pixel_errors, trajectory_metrics

    true = sweep.poses
    pred_params = np.asarray(pred_params, dtype=np.float64)
    pred = integrate(pred_params, anchor=true[0])
    true_params = poses_to_params(true)
    row = {"case": sweep.name, "n_frames": sweep.n_frames}
    row.update(trajectory_metrics(true, pred, spacing=sweep.spacing, frame_shape=sweep.shape, roi=field_roi(sweep)))
    row.update(pixel_errors(true, pred, spacing=sweep.spacing, frame_shape=sweep.shape, step=pixel_step))
    corr = motion_correlation(true_params, pred_params)
    for k, d in enumerate(DOF):
        row[f"corr_{d}"] = float(corr[k])
    row["corr_mean"] = float(np.nanmean(corr)) if np.isfinite(corr).any() else float("nan")
    for k, d in enumerate(DOF):
        row[f"true_mean_{d}"] = float(true_params[:, k].mean())
        row[f"pred_mean_{d}"] = float(pred_params[:, k].mean())
    if sweep.masks is not None and sweep.masks.any():
        row.update(_mask_metrics(sweep, true, pred, voxel))
    return row


def _mask_metrics(sweep, true, pred, voxel) -> dict:
    import numpy as np

    from ..compounding import compound_masks
    from ..compounding.grid import grid_for_sweep
    from ..metrics import segmentation_metrics
    from ..sweep import Sweep

    masks = sweep.masks
    # One grid holding the masks posed by both trajectories (only the prostate's box matters).
    both = Sweep(np.concatenate([masks, masks]), sweep.spacing, name=sweep.name)
    grid = grid_for_sweep(both, np.concatenate([true, pred]), spacing=voxel, field=masks.any(axis=0))
    lab_true = compound_masks(masks, true, grid, sweep.spacing, field=sweep.field)
    lab_pred = compound_masks(masks, pred, grid, sweep.spacing, field=sweep.field)
    return segmentation_metrics(lab_true, lab_pred, float(np.prod(grid.spacing)))


# -- estimators ------------------------------------------------------------------------------

def make_estimator(args, train_rows, progress, stage_dir):
    """-> (callable sweep -> (T-1, 6) params, description dict)."""
    if args.model:
        from ..checkpoint import load_motion_model
        from ..inference import estimate_motion
        from ..runtime import resolve_device

        model = load_motion_model(args.model, resolve_device(args.device))

        def estimate(sweep):
            return estimate_motion(model, sweep, stride=args.stride, batch_size=args.batch_size).params

        return estimate, {"model": str(args.model), "n_frames": model.n_frames}
    from ..baselines import BASELINE_KINDS

    progress.stage("fit baseline", len(train_rows))

    def sweeps():  # one sweep in memory at a time
        for k, r in enumerate(train_rows):
            yield load_case(r)
            progress.update(k + 1, len(train_rows))

    baseline = BASELINE_KINDS[args.method]()
    baseline.fit(sweeps())
    baseline.save(stage_dir / "baseline.json")
    return baseline.predict, {"method": args.method, "n_train_cases": len(train_rows), "fitted": baseline.to_dict()}


# -- outputs ---------------------------------------------------------------------------------

def _write_csv(path, rows: list[dict]) -> None:
    import csv

    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})


def _write_motion(path, true_params, pred_params) -> None:
    import numpy as np

    head = ",".join([f"true_{d}" for d in DOF] + [f"pred_{d}" for d in DOF])
    np.savetxt(path, np.hstack([true_params, pred_params]), delimiter=",", header=head, comments="", fmt="%.6g")


def _plot_case(plots, sweep, pred_params) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ..geometry import integrate, poses_to_params

    true = sweep.poses
    pred = integrate(pred_params, anchor=true[0])
    h, w = sweep.shape
    c = np.array([(w - 1) / 2 * sweep.spacing[0], (h - 1) / 2 * sweep.spacing[1], 0, 1])
    ct, cp = (true @ c)[:, :3], (pred @ c)[:, :3]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (i, j) in zip(axes, [(0, 1), (0, 2), (1, 2)]):
        ax.plot(ct[:, i], ct[:, j], "k-", label="tracked")
        ax.plot(cp[:, i], cp[:, j], "g-", label="estimate")
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend()
    fig.suptitle(f"{sweep.name}: frame centre trajectory (world mm)")
    fig.tight_layout()
    fig.savefig(plots / f"{sweep.name}_trajectory.png", dpi=80)
    plt.close(fig)
    tp = poses_to_params(true)
    fig, axes = plt.subplots(6, 1, figsize=(8, 10), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(tp[:, k], "k-", lw=1, label="tracked")
        ax.plot(pred_params[:, k], "g-", lw=1, label="estimate")
        ax.set_ylabel(DOF[k] + (" (mm)" if k < 3 else " (deg)"))
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("frame gap")
    fig.tight_layout()
    fig.savefig(plots / f"{sweep.name}_motion.png", dpi=80)
    plt.close(fig)


def _plot_summary(plots, rows, label) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = [k for k in ("distance_error_mm", "frame_error_mm", "final_drift_mm", "drift_rate_percent", "dice")
            if any(k in r for r in rows)]
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 3.5))
    for ax, k in zip(np.atleast_1d(axes), keys):
        v = [r[k] for r in rows if k in r and np.isfinite(r[k])]
        ax.boxplot(v)
        ax.set_title(k, fontsize=9)
        ax.set_xticks([])
    fig.suptitle(f"{label}: {len(rows)} cases")
    fig.tight_layout()
    fig.savefig(plots / "summary.png", dpi=80)
    plt.close(fig)


def _model_label(path) -> str:
    """``runs/dc2net/best.safetensors`` -> "dc2net"; ``model.safetensors`` -> "model"."""
    stem = path.name.split(".")[0]
    return path.parent.name if stem in ("best", "last") and path.parent.name else stem


def run(args) -> int:
    import datetime
    import json
    import time
    from pathlib import Path

    import numpy as np

    from ..errors import DC2Error
    from ..geometry import poses_to_params
    from ..io.outputs import OutputDir
    from ..metrics import summarize
    from ..progress import Progress

    if args.stride < 1 or args.batch_size < 1 or args.pixel_step < 1:
        raise DC2Error("--stride, --batch-size and --pixel-step must be >= 1")
    if args.voxel is not None and not args.voxel > 0:
        raise DC2Error(f"--voxel must be a positive size in mm, got {args.voxel}")
    progress = Progress(args.progress_format)
    rows = read_manifest(args.data)
    test_rows = split_rows(rows, args.split, args.data)
    if args.max_cases:
        test_rows = test_rows[: args.max_cases]
    train_rows = split_rows(rows, "train", args.data) if args.method else []
    label = args.label or args.method or _model_label(Path(args.model))
    t0 = time.perf_counter()
    with OutputDir(args.out, overwrite=args.overwrite) as stage:
        estimate, desc = make_estimator(args, train_rows, progress, stage)
        (stage / "motion").mkdir()
        plots = stage / "plots"
        if not args.no_plots:
            plots.mkdir()
        results = []
        progress.stage("evaluate", len(test_rows))
        for k, r in enumerate(test_rows):
            sweep = load_case(r)
            sweep = sweep.with_(name=r["case"])
            pred = np.asarray(estimate(sweep), dtype=np.float64)
            if pred.shape != (sweep.n_frames - 1, 6):
                raise DC2Error(f"the estimator returned motion of shape {pred.shape} for {sweep.n_frames} frames")
            row = {"patient": r["patient"], **evaluate_case(sweep, pred, voxel=args.voxel, pixel_step=args.pixel_step)}
            results.append(row)
            _write_motion(stage / "motion" / f"{r['case']}.csv", poses_to_params(sweep.poses), pred)
            if not args.no_plots:
                _plot_case(plots, sweep, pred)
            progress.update(k + 1, len(test_rows), case=r["case"])
        progress.close()
        summary = summarize(results)
        _write_csv(stage / "cases.csv", results)
        (stage / "cases.json").write_text(json.dumps(results, indent=1))
        _write_csv(stage / "summary.csv", [{"metric": k, **v} for k, v in summary.items()])
        info = {"label": label, "data": str(args.data), "split": args.split, "n_cases": len(results),
                "seconds": round(time.perf_counter() - t0, 1),
                "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                **desc, "summary": summary, "cases": results}
        (stage / "summary.json").write_text(json.dumps(info, indent=1))
        if not args.no_plots and results:
            _plot_summary(plots, results, label)
    s = summary
    line = ", ".join(f"{k} {s[k]['mean']:.3g}±{s[k]['std']:.2g}" for k in
                     ("distance_error_mm", "final_drift_mm", "drift_rate_percent", "dice") if k in s)
    print(f"dc2 evaluate: {label} on {len(results)} {args.split} cases: {line}; wrote {args.out}")
    return 0
