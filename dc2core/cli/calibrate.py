"""``dc2 calibrate``: adapt motion estimation to the user's probe from 1-10 tracked sweeps."""
from __future__ import annotations

from ..options import NONNEG_INT, POS_FLOAT, argparse_type, device_name

NAME = "calibrate"
#: Fine-tuning epochs of a speckle-net base by default (docs/results.md, "Cross-probe": the ablation).
SPECKLE_EPOCHS = 4
HELP = "adapt motion estimation to your probe from 1-10 tracked sweeps (writes a --model file)"
DESCRIPTION = """Adapt motion estimation to your probe from 1 to 10 tracked sweeps in any format DC2
reads (PLUS .igs.mha / .seq.mha, Slicer .seq.nrrd, TUS-REC .h5, or a video / image folder with
--pixel-spacing and one --poses-csv per sweep). All sweeps must have one frame size and pixel
spacing (one probe, one depth setting).

Without --base, or with a hybrid .json --base: fits the hybrid estimator (in-plane motion by
registration, out-of-plane by speckle decorrelation with per-depth curves calibrated on these
sweeps) and writes MODEL.json. With a speckle-net .json --base (dc2core/weights/speckle_net.json or
one of dc2 train-speckle): fine-tunes its patch network on these sweeps for --epochs (default 4;
0: none), measures the per-depth scale of its distances, refits its sign, prior and uncertainty,
and with 3 or more sweeps fits a drift band on sweeps each fold of the same calibration did not
see (leave-one-out, at most 4 folds: with fine-tuning, each fold costs about one calibration);
writes MODEL.json with MODEL.safetensors and MODEL.onnx beside it. With a .safetensors --base:
fine-tunes that motion network on the sweeps (as dc2 train --init) and writes MODEL.safetensors.
Either file is an ordinary --model for dc2 reconstruct, dc2 batch and dc2 evaluate, and records in
its provenance the sweeps, frame size, pixel spacing and probe settings it was calibrated on, and the
--base file (resolved path, SHA-256 and its own provenance; dc2 evaluate refuses to score the sweeps of
either without --allow-training-data)."""


def configure(p) -> None:
    from .. import options as o
    from ..progress import add_progress_argument

    p.add_argument("sweeps", nargs="+", metavar="TRACKED_SWEEP", help="tracked sweeps of the probe (1-10)")
    p.add_argument("--out", required=True, help="the model to write: MODEL.json (hybrid or speckle-net) or "
                                                "MODEL.safetensors (with a .safetensors --base)")
    p.add_argument("--base", help="start from this model: a hybrid .json (its settings), a speckle-net .json "
                                  "(fine-tuned) or a .safetensors network (fine-tuned)")
    o.add_arguments(p, o.INPUT)  # --pixel-spacing, --calibration, --reference: as every command reads sweeps
    p.add_argument("--poses-csv", nargs="+", metavar="CSV",
                   help="one poses CSV per sweep, in order (per-frame frame_to_world: index + 16 numbers), for "
                        "videos and image folders")
    p.add_argument("--epochs", type=NONNEG_INT, default=None,
                   help="fine-tuning epochs: of a .safetensors network (default 4), of a speckle-net's patch network "
                        f"(default {SPECKLE_EPOCHS}; 0: its depth scale and statistics only)")
    p.add_argument("--lr", type=POS_FLOAT, default=None, help="fine-tuning learning rate (default: the preset's)")
    p.add_argument("--seed", type=NONNEG_INT, default=0, help="fine-tuning seed (default 0)")
    p.add_argument("--freeze-bn", action="store_true",
                   help="with a .safetensors --base: keep its BatchNorm statistics instead of recomputing them on "
                        "these sweeps (better for a probe the base was trained on, worse for a new one: "
                        "docs/training.md)")
    p.add_argument("--device", type=argparse_type(device_name), default="cpu",
                   help="where a network is fine-tuned: cpu (default), cuda, cuda:N, auto")
    p.add_argument("--overwrite", action="store_true", help="replace an existing MODEL")
    add_progress_argument(p)


def _read(paths, args):
    from ..errors import DC2Error
    from ..io import read_sweep, require_metric_spacing

    poses_csv = args.poses_csv
    if poses_csv and len(poses_csv) != len(paths):
        raise DC2Error(f"--poses-csv needs one CSV per sweep: {len(paths)} sweeps, {len(poses_csv)} CSVs")
    csvs = poses_csv or [None] * len(paths)
    spacing = tuple(args.pixel_spacing) if args.pixel_spacing else None
    return [require_metric_spacing(read_sweep(p, masks=None, spacing=spacing, poses_csv=c, calibration=args.calibration,
                                              reference=args.reference))
            for p, c in zip(paths, csvs)]


def _without_masks(paths, args) -> list:
    """The sweeps given, less ``X_mask.<ext>`` where ``X.<ext>`` is given too: the mask files DC2 writes
    beside each sweep (``dc2 simulate``, the Slicer module), which a shell glob such as
    ``rec*.igs.mha`` picks up with them (``dc2 batch`` leaves them out the same way); said on stderr."""
    import sys
    from pathlib import Path

    given = {str(Path(p)) for p in paths}
    keep, masks = [], []
    for p in paths:
        q = Path(p)
        stem, dot, ext = q.name.partition(".")
        if stem.endswith("_mask") and str(q.with_name(stem[:-5] + dot + ext)) in given:
            masks.append(p)
        else:
            keep.append(p)
    if masks:
        if args.poses_csv:  # one CSV per argument: leaving some out would shift the pairing
            return list(paths)
        print(f"dc2 calibrate: leaving out {len(masks)} mask file(s) beside their sweeps: {', '.join(masks[:3])}"
              + (" ..." if len(masks) > 3 else ""), file=sys.stderr)
    return keep


def _runs(runs, cut) -> dict:
    """Provenance of sweeps cut where frames were left out: the cut (``dropouts``) and the gaps
    actually fitted on (``n_gaps``, over the runs); the ``sweeps`` stay the files."""
    return {"dropouts": cut, "n_gaps": int(sum(s.n_frames - 1 for s in runs))} if cut else {}


def run(args) -> int:
    import time
    from pathlib import Path

    from ..errors import DC2Error
    from ..io.outputs import check_new_path
    from ..progress import Progress
    from ..training.calibrate import calibrate_hybrid, calibration_runs, check_calibration_sweeps

    t0 = time.perf_counter()
    out = Path(args.out)
    base = Path(args.base) if args.base else None
    network = base is not None and base.suffix.lower() == ".safetensors"
    if base is not None and base.suffix.lower() not in (".json", ".safetensors"):
        raise DC2Error("--base must be a hybrid .json or a .safetensors network", path=base)
    if base is not None and not base.is_file():
        raise DC2Error("--base model not found", path=base)
    want = ".safetensors" if network else ".json"
    if out.suffix.lower() != want:
        raise DC2Error(f"--out must end in {want} ({'a fine-tuned network' if network else 'a hybrid estimator'})",
                       path=out)
    check_new_path(out, overwrite=args.overwrite)
    base_est = None
    if base is not None and not network:
        from ..estimators import load_estimator

        base_est = load_estimator(base)
        if base_est.kind not in ("hybrid", "speckle-net"):
            raise DC2Error(f"a .json --base must be a hybrid or speckle-net estimator, found kind {base_est.kind!r}",
                           path=base)
        if base_est.kind == "speckle-net":
            for suffix in (".safetensors", ".onnx"):
                check_new_path(out.with_suffix(suffix), overwrite=args.overwrite)
    args.sweeps = _without_masks(args.sweeps, args)
    if args.epochs is None:
        args.epochs = 4 if network else SPECKLE_EPOCHS
    if network and args.epochs < 1:
        raise DC2Error("--epochs must be >= 1 to fine-tune a network")
    sweeps = _read(args.sweeps, args)
    checked = check_calibration_sweeps(sweeps, args.sweeps)  # and what the model records of them
    progress = Progress(args.progress_format)
    n_files = len(sweeps)
    # cut where a reader left frames out (INVALID statuses): nothing is fitted across them, and the
    # drift bands leave a whole sweep out at a time (groups)
    sweeps, paths, groups, cut = calibration_runs(sweeps, args.sweeps, progress=progress)
    if network:
        from ..runtime import setup_torch
        from ..training.calibrate import finetune_network

        setup_torch()
        prov = {**checked.provenance(base=base), **_runs(sweeps, cut)}
        finetune_network(base, sweeps, out, epochs=args.epochs, seed=args.seed, lr=args.lr, device=args.device,
                         provenance=prov, progress=progress, freeze_bn=args.freeze_bn)
        what = f"{base.name} fine-tuned for {args.epochs} epochs"
    elif base_est is not None and base_est.kind == "speckle-net":
        from ..runtime import setup_torch
        from ..training.speckle import calibrate_speckle, measure_unscaled, speckle_drift_band

        setup_torch()
        # Without fine-tuning the band and the depth scale read the same measurements: taken once.
        raw = measure_unscaled(base_est, sweeps, progress=progress) if args.epochs == 0 else None
        # Before the base changes: each fold calibrates a copy of it exactly as below, on the other sweeps.
        lr = args.lr or 3e-4
        band = speckle_drift_band(base_est, sweeps, epochs=args.epochs, lr=lr, seed=args.seed, progress=progress,
                                  raw=raw, groups=groups)
        est, summary = calibrate_speckle(base_est, sweeps, epochs=args.epochs, lr=lr, seed=args.seed,
                                         progress=progress, raw=raw)
        trained = {k: v for k, v in est.provenance.items() if k != "calibration"}
        est.provenance = {**trained, "calibration": {
            **checked.provenance(base=base, seconds=time.perf_counter() - t0), **_runs(sweeps, cut),
            "fine_tuning": {k: v for k, v in summary.items() if k != "history"}}}
        est.uncertainty = band
        est.save(out)
        what = (f"speckle-net, patch network fine-tuned for {args.epochs} epochs, depth scale "
                f"{', '.join(f'{v:.2f}' for v in est.depth_scale)} ("
                + (f"drift band: {band.calibrated_on}; " if band is not None
                   else "no drift band: it needs 3 or more sweeps; ") + f"sign {est.sign:+.0f}, "
                f"{100 * est.sign_agreement:.0f} % of the calibration gaps move that way)")
    else:
        from ..estimators.base import save_json
        from ..io.outputs import atomic_file
        from ..training.calibrate import hybrid_drift_band, measure_sweeps

        measured = measure_sweeps(sweeps, base_est, progress=progress)
        est = calibrate_hybrid(sweeps, base=base_est, progress=progress, measured=measured)
        band = hybrid_drift_band(sweeps, base_est, measured=measured, progress=progress, groups=groups)
        est.provenance = {**checked.provenance(base=base, seconds=time.perf_counter() - t0), **_runs(sweeps, cut)}
        spec = est.to_dict()
        if band is not None:  # the drift band of report.json's uncertainty and trust (docs/uncertainty.md)
            spec["uncertainty"] = band.to_dict()
        with atomic_file(out, overwrite=args.overwrite) as tmp:
            save_json(spec, tmp)
        what = (f"hybrid estimator (sign {est.sign:+.0f}, {100 * est.sign_agreement:.0f} % of the calibration gaps "
                "move that way; " + (f"drift band from a leave-one-out over the {n_files} sweeps)" if band is not None
                                     else "no drift band: it needs 3 or more sweeps)"))
    progress.close()
    runs = f" cut into {len(sweeps)} runs between frames left out" if cut else ""
    print(f"dc2 calibrate: {out}: {what}, from {n_files} sweeps{runs} ({sum(s.n_frames for s in sweeps)} frames, "
          f"{sweeps[0].shape[0]}x{sweeps[0].shape[1]} at {sweeps[0].spacing[0]:.4g} x {sweeps[0].spacing[1]:.4g} mm) "
          f"in {time.perf_counter() - t0:.0f} s")
    print(_lever_note(sweeps))
    return 0


def _lever_note(sweeps) -> str:
    """One line on the calibration sweeps' tracked tilt levers: the estimate splits tZ and αX as
    they do on average, so a sweep that pivots elsewhere has its tilt misread (docs/evaluation.md)."""
    from ..training.calibrate import sweep_tilt_lever

    levers = [v for v in (sweep_tilt_lever(s) for s in sweeps) if v is not None]
    if not levers:
        return "dc2 calibrate: the sweeps do not tilt: the estimate has no tilt lever to learn from them"
    return (f"dc2 calibrate: the sweeps' tilt lever (how far above the image's origin they pivot) is "
            f"{min(levers):.0f} to {max(levers):.0f} mm; scan as they were made: sweeps about another pivot get their "
            "tilt misread in proportion "
            "(docs/evaluation.md, \"A limit: the tilt's lever\")")
