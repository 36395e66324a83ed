"""dc2 evaluate: a motion model or a non-learned baseline against the tracked test sweeps of a dataset.

Output folder::

    cases.csv, cases.json     one row per test case (every metric of docs/evaluation.md)
    summary.csv, summary.json mean, std and n of every metric; summary.json also holds the
                              per-case rows, the per-DOF correlations and the run's settings
    motion/<case>.csv         true and predicted (T-1, 6) inter-frame motion, mm/deg
    estimator.json            the fitted classical estimator (for --method; a --model for
                              dc2 reconstruct / evaluate), with the training cases it was fitted
                              on in its provenance
    uncertainty.json          the estimator's drift band calibrated on these cases (>= 3 cases;
                              dc2core/uncertainty.py): put it beside a model as
                              <stem>.uncertainty.json (or under "uncertainty" in a .json
                              estimator) and reconstructions report their band
    plots/<case>_trajectory.png, plots/<case>_motion.png, plots/summary.png
"""
from __future__ import annotations

NAME = "evaluate"
HELP = "measure a motion estimator (a model file, or linear / decorrelation fitted here) on a dataset's test cases"
DESCRIPTION = (
    "Estimate the motion of every tracked test sweep of a dataset (manifest.csv with columns case, "
    "patient, split, path, mask_path) with a motion estimator file (--model: a .safetensors network or a "
    "fitted .json estimator) or a classical estimator fitted on the dataset's training split "
    "(--method linear|decorrelation), anchor the estimate at the first "
    "tracked pose, and write the paper's metrics (distance error, frame error, final drift, drift rate, "
    "prostate Dice and volume error), the TUS-REC pixel errors and per-DOF correlations, per case and "
    "summarised, with plots, and the estimator's warnings per case. Cases the model was trained, validated "
    "or calibrated on (by its provenance: the same file, or the same case name in the same dataset folder) "
    "are refused unless --allow-training-data, which lists them in summary.json's leakage."
)



def configure(p):
    from ..estimators import FITTED_KINDS
    from ..options import POS_FLOAT, POS_INT, argparse_type, device_name
    from ..progress import add_progress_argument

    pos_int, pos_float = POS_INT, POS_FLOAT
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="motion estimator file to evaluate (.safetensors network or fitted .json)")
    src.add_argument("--method", choices=sorted(FITTED_KINDS), help="classical estimator, fitted on split=train")
    p.add_argument("--data", required=True, help="dataset folder holding manifest.csv")
    p.add_argument("--split", default="test",
                   help="split to evaluate (default test; all: every case of the manifest, for a set made only to "
                        "test on; not with --method, which is fitted on split=train)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--label", default=None, help="method name written in the results (default from --model/--method)")
    p.add_argument("--stride", type=pos_int, default=1, help="sliding-window stride of a network (default 1)")
    p.add_argument("--batch-size", type=pos_int, default=16, help="windows per network batch")
    p.add_argument("--device", type=argparse_type(device_name), default="auto",
                   help="auto (CUDA if available), cpu, cuda, cuda:N or mps")
    p.add_argument("--voxel", type=pos_float, default=None, help="voxel size (mm) of the Dice grid (default: mean pixel spacing)")
    p.add_argument("--pixel-step", type=pos_int, default=4, help="pixel subsampling of the TUS-REC GPE/LPE (default 4)")
    p.add_argument("--allow-training-data", action="store_true",
                   help="score cases the model (or the --method estimator) was trained, validated or calibrated on, "
                        "as its provenance records them; refused otherwise, since such scores are not held out. "
                        "They are then warned about, flagged per case (seen_in_training) and listed in "
                        "summary.json's leakage")
    p.add_argument("--allow-mixed-settings", action="store_true",
                   help="--method hybrid: fit it on training sweeps of several frame sizes or pixel spacings (refused "
                        "otherwise, as dc2 calibrate refuses them); it then records their pixel-spacing range and "
                        "warns outside it")
    p.add_argument("--max-cases", type=pos_int, default=None, help="evaluate at most this many cases (smoke runs)")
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
    from ..io.manifest import read_row_sweep

    sweep = read_row_sweep(row, masks=row["mask_path"] if row.get("mask_path") else "auto")
    sweep.require_poses(why="evaluation")
    return sweep


def load_eval_case(row: dict):
    """(sweep, tracked frames) of one test row: every image, for the estimate, and the frames whose
    tracking is valid, to score it on (:func:`dc2core.io.read_all_images`; the same sweep when every
    frame's tracking is valid)."""
    from ..io import read_all_images

    from ..io.manifest import row_read_kwargs

    sweep, truth = read_all_images(row["path"], masks=row["mask_path"] if row.get("mask_path") else "auto",
                                   tracking="require", **row_read_kwargs(row))
    (truth or sweep).require_poses(why="evaluation")
    return sweep, truth


def split_rows(rows: list[dict], split: str, data_dir) -> list[dict]:
    from ..errors import DC2Error

    sel = list(rows) if split == "all" else [r for r in rows if r["split"] == split]
    if not sel:
        have = sorted({r["split"] for r in rows})
        raise DC2Error(f"the manifest has no case in split {split!r} (splits: {', '.join(have) or 'none'})",
                       path=f"{data_dir}/manifest.csv")
    return sel


# -- estimators ------------------------------------------------------------------------------

def make_estimator(args, train_rows, progress, stage_dir, loaded=None):
    """-> (a MotionEstimator, description dict for summary.json).

    With --method, the estimator is fitted on ``train_rows`` and saved to ``estimator.json`` with
    its provenance (:func:`fit_provenance`): the training cases' names and files, so that a later
    ``dc2 evaluate --model estimator.json`` knows them. The hybrid's sweeps are checked as
    ``dc2 calibrate`` checks its own (:class:`~dc2core.training.calibrate.CalibrationSweeps`:
    tracked, at least 10 frames, one frame size and pixel spacing unless --allow-mixed-settings)."""
    from ..estimators import fit_estimator

    if args.model:  # ``loaded``: the --model estimator :func:`run` loaded already (to check the sweeps)
        est = loaded if loaded is not None else load_model_estimator(args)
        return est, est.describe()
    checked = None
    if args.method == "hybrid":
        from ..training.calibrate import CalibrationSweeps

        checked = CalibrationSweeps(one_setting=not args.allow_mixed_settings,
                                    advice="the hybrid is calibrated for one probe setting, as dc2 calibrate "
                                           "refuses mixed sweeps (pass --allow-mixed-settings to fit it on them)")
    progress.stage("fit estimator", len(train_rows))

    from ..training.data import split_at_dropouts

    def sweeps():  # one sweep in memory at a time; cut where frames were left out (no gap spans them)
        for k, r in enumerate(train_rows):
            sweep = load_case(r).with_(name=r["case"])
            if checked is not None:  # the whole file: frame size, spacing, frames
                checked.add(sweep, r["path"])
            yield from split_at_dropouts(sweep, 2)[0]
            progress.update(k + 1, len(train_rows))

    est = fit_estimator(args.method, sweeps())
    prov = fit_provenance(args, train_rows, checked)
    from ..estimators.base import save_json

    if hasattr(est, "provenance"):  # the hybrid keeps it (its spacing check reads it)
        est.provenance = prov
    save_json({**est.to_dict(), "provenance": prov}, stage_dir / "estimator.json")
    return est, {"method": args.method, "n_train_cases": len(train_rows), "fitted": est.describe()}


def load_model_estimator(args):
    """The estimator of ``--model``."""
    from ..estimators import load_estimator

    return load_estimator(args.model, device=args.device, stride=args.stride, batch_size=args.batch_size)


def check_test_rows(rows: list[dict], need: int, progress, manifest) -> None:
    """Read every test sweep once before anything is fitted or estimated, so that one that cannot be
    scored (missing, unreadable, untracked, or shorter than the estimator's ``need`` frames) stops the
    run at its start, with every such sweep named, not after hours at the case it reaches."""
    from ..errors import DC2Error

    progress.stage("check test sweeps", len(rows))
    bad = []  # (case, why)
    for k, r in enumerate(rows):
        try:
            sweep, truth = load_eval_case(r)
            sweep.require_frames(need, why="the estimator")
            (truth or sweep).require_frames(2, why="scoring (tracked frames)")
        except DC2Error as e:
            bad.append((r["case"], str(e)))
        progress.update(k + 1, len(rows), case=r["case"])
    progress.close()
    if bad:
        shown = "; ".join(f"{c}: {why}" for c, why in bad[:5]) + (
            f"; and {len(bad) - 5} more ({', '.join(c for c, _ in bad[5:])})" if len(bad) > 5 else "")
        raise DC2Error(f"{len(bad)} of {len(rows)} test sweeps cannot be scored, so nothing was run: {shown}. Fix or "
                       "remove them from the manifest", path=manifest)


def fit_provenance(args, train_rows, checked=None) -> dict:
    """What an estimator fitted by ``dc2 evaluate --method`` records: the dataset folder, the split,
    every training case (name, patient, file) and, for the hybrid, what ``dc2 calibrate``'s models
    record of their sweeps (``checked``: its :class:`~dc2core.training.calibrate.CalibrationSweeps`)."""
    import time
    from pathlib import Path

    from .. import __version__
    from ..provenance import manifest_records

    by = f"dc2 evaluate --method {args.method}"
    head = checked.provenance(calibrated_by=by) if checked is not None else {
        "fitted_by": by, "dc2_version": __version__, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    return {**head, "data": str(Path(args.data).resolve()), "split": "train",
            "cases": manifest_records(train_rows, args.data)}


def training_leakage(args, rows, train_rows) -> dict:
    """Which of the evaluated ``rows`` the estimator saw (summary.json's ``leakage``): with --method,
    the training split it is fitted on; with --model, the sweeps its provenance records, its own and
    those of the models it was made from (:mod:`dc2core.provenance`)."""
    from pathlib import Path

    from ..provenance import manifest_records, model_sources, recorded_sweeps, training_overlap

    if args.method:
        where = f"the {args.method} estimator fitted here on split train"
        recorded = [{**c, "role": "train", "where": where} for c in manifest_records(train_rows, args.data)]
        sources = [where]
    else:
        found = model_sources(args.model) if Path(args.model).is_file() else []
        recorded = [e for f, prov in found for e in recorded_sweeps(prov, where=f)]
        sources = [f for f, _ in found]
    info = {"checked_against": sources, "recorded_sweeps": len(recorded),
            "overlap": training_overlap(rows, args.data, recorded), "allowed": bool(args.allow_training_data)}
    if not recorded:
        info["note"] = ("the model's provenance records no training or calibration sweeps (a file made by hand, or "
                        "before DC2 recorded them): whether it saw these cases is unknown")
    return info


def _seen_cases(overlap) -> dict:
    """case -> "train, val ..." (how the model saw it) of a leakage overlap."""
    seen: dict = {}
    for o in overlap:
        roles = seen.setdefault(o["case"], [])
        if o["seen_as"] not in roles:
            roles.append(o["seen_as"])
    return {c: ", ".join(r) for c, r in seen.items()}


def _leakage_text(leak, n_rows, split) -> str:
    seen = _seen_cases(leak["overlap"])
    where = sorted({o["in"] for o in leak["overlap"]})
    listed = ", ".join(f"{c} ({how})" for c, how in list(seen.items())[:6]) + (" ..." if len(seen) > 6 else "")
    return (f"{len(seen)} of the {n_rows} {split} cases were seen by the model ({'; '.join(where)}): {listed}; "
            "their scores are not held out")


# -- outputs ---------------------------------------------------------------------------------

def _write_csv(path, rows: list[dict]) -> None:
    import csv

    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:  # a list (the estimator's warnings) in one cell
            w.writerow({k: "; ".join(map(str, r[k])) if isinstance(r.get(k), list) else r.get(k, "") for k in keys})


def _write_motion(path, true_params, pred_params) -> None:
    import numpy as np

    from ..evaluation import DOF

    head = ",".join([f"true_{d}" for d in DOF] + [f"pred_{d}" for d in DOF])
    np.savetxt(path, np.hstack([true_params, pred_params]), delimiter=",", header=head, comments="", fmt="%.6g")


def _plot_case(plots, sweep, pred_params) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ..evaluation import DOF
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

    from ..errors import DC2Error
    from ..evaluation import evaluate_sweep, motion_at, tracked_index
    from ..geometry import poses_to_params
    from ..uncertainty import find_drift_model, fit_drift_model, propagate
    from ..io.outputs import OutputDir
    from ..metrics import summarize
    from ..progress import Progress

    progress = Progress(args.progress_format)
    rows = read_manifest(args.data)
    if args.method and args.split == "all" and not args.allow_training_data:
        raise DC2Error(f"--split all with --method {args.method} would score the training sweeps it is fitted on: "
                       "give a split, or a --model fitted elsewhere (or --allow-training-data to score them anyway)",
                       path=f"{args.data}/manifest.csv")
    test_rows = split_rows(rows, args.split, args.data)
    if args.max_cases:
        test_rows = test_rows[: args.max_cases]
    train_rows = split_rows(rows, "train", args.data) if args.method else []
    # Cases the model saw are not held out: refused before any work, or scored and flagged when allowed.
    leak = training_leakage(args, test_rows, train_rows)
    if leak["overlap"] and not args.allow_training_data:
        raise DC2Error(_leakage_text(leak, len(test_rows), args.split) + ". Evaluate it on cases it never saw, or "
                       "pass --allow-training-data to score them anyway (summary.json then lists them under "
                       "'leakage')", path=args.model or f"{args.data}/manifest.csv")
    seen = _seen_cases(leak["overlap"])
    if seen:
        progress.message("warning: " + _leakage_text(leak, len(test_rows), args.split)
                         + " (--allow-training-data: flagged per case as seen_in_training, listed in summary.json's "
                           "leakage)")
    label = args.label or args.method or _model_label(Path(args.model))
    t0 = time.perf_counter()
    from ..estimators.base import frames_needed

    loaded = load_model_estimator(args) if args.model else None  # once: the sweeps are checked against it
    check_test_rows(test_rows, frames_needed(loaded) if loaded is not None else 2, progress,
                    f"{args.data}/manifest.csv")
    with OutputDir(args.out, overwrite=args.overwrite) as stage:
        estimator, desc = make_estimator(args, train_rows, progress, stage, loaded)
        (stage / "motion").mkdir()
        plots = stage / "plots"
        if not args.no_plots:
            plots.mkdir()
        results, drift_cases = [], []
        warned: dict = {}  # warning -> the cases that got it (each printed once, as dc2 reconstruct prints them)
        progress.stage("evaluate", len(test_rows))
        for k, r in enumerate(test_rows):
            sweep, truth = load_eval_case(r)
            sweep, truth = sweep.with_(name=r["case"]), (None if truth is sweep else truth.with_(name=r["case"]))
            index = None if truth is None else tracked_index(sweep, truth)  # frames with valid tracking
            truth = truth or sweep
            estimate = estimator.predict(sweep.with_(poses=None))  # every image
            pred = estimate.params
            row = {"case": r["case"], "patient": r["patient"],
                   **evaluate_sweep(truth, pred, voxel_mm=args.voxel, pixel_step=args.pixel_step, index=index)}
            for w in sweep.meta.get("read_warnings", []):  # e.g. frames whose tracking is INVALID
                progress.message(f"warning: {r['case']}: {w}")
            if sweep.meta.get("read_warnings"):
                row["read_warnings"] = "; ".join(sweep.meta["read_warnings"])
            band = find_drift_model(estimator, estimate, sweep.spacing)  # a blend's: of the members it used here
            if band is not None:  # the estimator's own drift band, and whether it held here
                p90 = propagate(pred, band, frame_shape=sweep.shape, spacing=sweep.spacing).final_drift_mm_p90
                row["final_drift_mm_p90"] = p90
                row["drift_within_band"] = float(row["final_drift_centre_mm"] <= p90)
            row["warnings"] = [str(w) for w in estimate.warnings]
            for w in row["warnings"]:
                if w not in warned:
                    progress.message(f"warning: {r['case']}: {w}")
                warned.setdefault(w, []).append(r["case"])
            if r["case"] in seen:
                row["seen_in_training"] = seen[r["case"]]
            results.append(row)
            scored = pred if index is None else motion_at(pred, index)  # the estimate at the tracked frames
            drift_cases.append((poses_to_params(truth.poses), scored, truth.shape, truth.spacing))
            _write_motion(stage / "motion" / f"{r['case']}.csv", poses_to_params(truth.poses), scored)
            if not args.no_plots:
                _plot_case(plots, truth, scored)
            progress.update(k + 1, len(test_rows), case=r["case"])
        progress.close()
        summary = summarize(results)
        if len(drift_cases) >= 3:
            fit_drift_model(drift_cases, calibrated_on=f"{args.data} split={args.split} ({len(drift_cases)} sweeps)"
                            ).save(stage / "uncertainty.json")
        _write_csv(stage / "cases.csv", results)
        (stage / "cases.json").write_text(json.dumps(results, indent=1))
        _write_csv(stage / "summary.csv", [{"metric": k, **v} for k, v in summary.items()])
        n_warned = sum(1 for r in results if r["warnings"])
        warnings = {"n": sum(len(r["warnings"]) for r in results), "n_cases": n_warned,
                    "by_message": [{"warning": w, "cases": c} for w, c in warned.items()]}
        if n_warned:
            progress.message(f"{warnings['n']} estimator warning(s) on {n_warned} of {len(results)} cases (cases.json "
                             "and summary.json: warnings)")
        info = {"label": label, "data": str(Path(args.data).resolve()), "split": args.split, "n_cases": len(results),
                "seconds": round(time.perf_counter() - t0, 1),
                "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                **desc, "leakage": leak, "warnings": warnings, "summary": summary, "cases": results}
        (stage / "summary.json").write_text(json.dumps(info, indent=1))
        if not args.no_plots and results:
            _plot_summary(plots, results, label)
    s = summary
    line = ", ".join(f"{k} {s[k]['mean']:.3g}" + (f"±{s[k]['std']:.2g}" if s[k]["std"] is not None else "")
                     for k in ("distance_error_mm", "final_drift_mm", "drift_rate_percent", "dice")
                     if k in s and s[k]["mean"] is not None)
    note = f" ({len(seen)} of them seen in training: not held out)" if seen else ""
    print(f"dc2 evaluate: {label} on {len(results)} {args.split} cases{note}: {line}; wrote {args.out}")
    return 0
