"""``dc2 train-speckle``: train the speckle-net estimator (learned out-of-plane motion from
native-resolution patches, registration in-plane) on tracked sweeps of many probes."""
from __future__ import annotations

from ..options import NONNEG_INT, POS_FLOAT, POS_INT

NAME = "train-speckle"
HELP = "train the speckle-net motion estimator on tracked sweeps (writes MODEL.json + MODEL.safetensors)"
DESCRIPTION = """Train the speckle-net estimator (docs/model.md, "speckle-net"): in-plane motion by
registration, out-of-plane motion from a small network that reads in-plane-compensated patch pairs at
about native resolution at known depths and lateral positions and gives each patch's elevational
distance with its variance. Reads the dataset folders' manifest.csv (dc2 simulate-dataset writes them):
rows of split train train, rows of split val validate (the epoch with the lowest validation loss is
kept) and rows of split test are left out, as dc2 train does (--train-splits train test also trains on
them, for folders made only to train on). The model records every sweep it read (case, split, file).
Writes MODEL.json (settings, sign, prior, uncertainty), MODEL.safetensors (the network) and MODEL.onnx
(its ONNX Runtime export, what inference on a CPU runs) beside it;
--model MODEL.json then works in reconstruct, batch, evaluate and live, and dc2 calibrate --base
MODEL.json adapts it to your probe."""


def configure(p) -> None:
    from ..progress import add_progress_argument

    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s) with manifest.csv")
    p.add_argument("--out", required=True, help="the model to write (MODEL.json; the network goes to MODEL.safetensors)")
    p.add_argument("--train-splits", nargs="+", choices=("train", "test"), default=["train"], metavar="SPLIT",
                   help="the manifest splits that train (default: train; val always validates; 'train test' for "
                        "dataset folders made only to train on, as the bundled model's recipe)")
    p.add_argument("--epochs", type=POS_INT, default=8, help="training epochs (default 8)")
    p.add_argument("--lr", type=POS_FLOAT, default=2e-3, help="peak learning rate (default 2e-3, one-cycle)")
    p.add_argument("--seed", type=NONNEG_INT, default=0, help="seed (default 0)")
    p.add_argument("--width", type=POS_INT, default=32, help="the network's width (default 32)")
    p.add_argument("--no-context", action="store_true",
                   help="no context pooled over the patches of a frame pair (an ablation)")
    p.add_argument("--patch-px", type=POS_INT, default=24,
                   help="pixels a side of the network's 5 mm patches (default 24: about the simulator's native 0.2 mm)")
    p.add_argument("--no-positions", action="store_true",
                   help="do not tell the network each patch's depth and lateral position (an ablation)")
    p.add_argument("--no-compensation", action="store_true",
                   help="cut the patches of both frames at the same pixels, without undoing the in-plane motion "
                        "(an ablation; the in-plane motion is still registered)")
    p.add_argument("--max-starts", type=POS_INT, default=None,
                   help="at most this many frame pairs per separation > 1 and sweep (default: all; neighbours always all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing MODEL")
    add_progress_argument(p)


def run(args) -> int:
    import json
    import time
    from pathlib import Path

    from ..errors import DC2Error
    from ..io.manifest import read_manifest, read_row_sweep
    from ..io.outputs import check_new_path
    from ..progress import Progress
    from ..runtime import setup_torch
    from ..training.data import split_sweeps_at_dropouts
    from ..training.speckle import train_speckle

    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise DC2Error("--out must end in .json (the network is written beside it as .safetensors)", path=out)
    check_new_path(out, overwrite=args.overwrite)
    for suffix in (".safetensors", ".onnx"):  # the network and its ONNX Runtime export, beside the JSON
        check_new_path(out.with_suffix(suffix), overwrite=args.overwrite)
    from ..provenance import manifest_records

    rows = [(d, r) for d in args.data for r in read_manifest(d)]
    splits = sorted(set(args.train_splits))
    train_rows = [(d, r) for d, r in rows if r["split"] in splits]
    val_rows = [(d, r) for d, r in rows if r["split"] == "val"]
    left = [r for _, r in rows if r["split"] not in splits and r["split"] != "val"]
    if not train_rows:
        raise DC2Error(f"no sweep of split {' or '.join(splits)} in the dataset folder(s) (splits there: "
                       f"{', '.join(sorted({r['split'] for _, r in rows}))})", path=args.data[0])
    prog = Progress(args.progress_format)
    left_splits = sorted({r["split"] for r in left})
    prog.message(f"training on split {'+'.join(splits)} ({len(train_rows)} sweeps), validating on split val "
                 f"({len(val_rows)} sweeps)" + (f"; left out: split {'+'.join(left_splits)} ({len(left)} sweeps)"
                                                if left else ""))
    setup_torch()
    t0 = time.perf_counter()
    # cut where the reader left frames out (INVALID statuses): no frame pair spans them; each row with
    # its manifest columns (calibration_path, transforms_path, pixel_spacing, poses_csv)
    train, _, cut_train = split_sweeps_at_dropouts([read_row_sweep(r, masks=None) for _, r in train_rows], 2,
                                                   progress=prog)
    val, _, cut_val = split_sweeps_at_dropouts([read_row_sweep(r, masks=None) for _, r in val_rows], 2,
                                               progress=prog)

    def log(row):
        if args.progress_format != "none":
            print(json.dumps(row), flush=True)

    from ..estimators.speckle_net import SpeckleNetEstimator

    est = SpeckleNetEstimator(width=args.width, context=not args.no_context, patch_px=args.patch_px,
                              positions=not args.no_positions, compensate=not args.no_compensation)
    est, summary = train_speckle(train, val, epochs=args.epochs, seed=args.seed, lr=args.lr,
                                 max_starts=args.max_starts, progress=prog, log=log, est=est)
    prog.close()
    from .. import __version__
    from ..checkpoint import machine_description

    est.provenance = {"trained_by": "dc2 train-speckle", "dc2_version": __version__,
                      "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine_description(),
                      "data": [str(Path(d).resolve()) for d in args.data], "train_splits": splits,
                      "train_sweeps": len(train), "val_sweeps": len(val),
                      "cases": [c for d, r in train_rows + val_rows for c in manifest_records([r], d)],
                      "training": summary,
                      **({"dropouts": {"train": cut_train, "val": cut_val}} if cut_train or cut_val else {}),
                      "pixel_spacing_mm_range": [float(min(s.spacing[0] for s in train)),
                                                 float(max(s.spacing[0] for s in train))]}
    est.save(out)  # replaces an existing MODEL (checked above) only once the new one is written
    print(f"dc2 train-speckle: {out}: {len(train)} training (split {'+'.join(splits)}), {len(val)} validation "
          f"(split val) sweeps" + (f", {len(left)} of split {'+'.join(left_splits)} left out" if left else "")
          + f", {summary['train_samples']} frame pairs, {args.epochs} epochs in {time.perf_counter() - t0:.0f} s")
    return 0
