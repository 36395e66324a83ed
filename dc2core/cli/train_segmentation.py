"""dc2 train-segmentation: train the per-frame prostate segmentation network."""
from __future__ import annotations

from ..options import NONNEG_INT, POS_FLOAT, POS_INT, argparse_type, device_name

NAME = "train-segmentation"
HELP = "train the 2D prostate segmentation network on a masked (e.g. simulated) dataset"
DESCRIPTION = (
    "Train a small MONAI UNet that segments the prostate in each frame (neighbouring frames as extra "
    "channels). DIR/manifest.csv lists the sweeps (case, patient, split, path, mask_path). The best "
    "epoch by validation Dice (pooled per patient) is written to RUN/best.safetensors; RUN/metrics.json "
    "holds the history and the val/test Dice. Copy best.safetensors to "
    "dc2core/weights/prostate_seg.safetensors to make it the bundled model."
)


def _ints(text: str) -> tuple[int, ...]:
    import argparse

    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    return vals


def configure(p) -> None:
    from ..progress import add_progress_argument

    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder holding manifest.csv")
    p.add_argument("--out", required=True, metavar="RUN", help="output folder (must not exist unless --overwrite)")
    p.add_argument("--epochs", type=POS_INT, default=10, help="training epochs (default 10)")
    p.add_argument("--size", type=POS_INT, default=96, help="frames are resized to SIZE x SIZE (default 96)")
    p.add_argument("--context", type=NONNEG_INT, default=1,
                   help="neighbouring frames each side as extra channels (default 1: frames t-1, t, t+1)")
    p.add_argument("--channels", type=_ints, default=(16, 32, 64, 128, 256),
                   help="UNet widths per level, comma-separated (default 16,32,64,128,256)")
    p.add_argument("--batch-size", type=POS_INT, default=16)
    p.add_argument("--lr", type=POS_FLOAT, default=1e-3, help="Adam learning rate (cosine-decayed)")
    p.add_argument("--samples-per-epoch", type=POS_INT, default=None, help="frames per epoch (default: all training frames)")
    p.add_argument("--temporal-sigma", type=POS_FLOAT, default=None,
                   help="Gaussian sigma (frames) of the smoothing used when validating (default: the inference default)")
    p.add_argument("--max-minutes", type=POS_FLOAT, default=None,
                   help="stop after the epoch that passes this wall time (the best epoch so far is kept)")
    p.add_argument("--seed", type=NONNEG_INT, default=0)
    p.add_argument("--threads", type=POS_INT, default=None, help="torch CPU threads (default: DC2_THREADS or all cores)")
    p.add_argument("--device", type=argparse_type(device_name), default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument("--overwrite", action="store_true", help="write into an existing RUN folder")
    add_progress_argument(p)


def run(args) -> int:
    import json

    from ..progress import Progress
    from ..runtime import resolve_device, setup_torch

    setup_torch(args.threads)
    from ..segmentation import SegConfig
    from ..segmentation.predict import DEFAULT_TEMPORAL_SIGMA
    from ..segmentation.train import SegTrainConfig, train_segmentation

    try:
        strides = (2,) * (len(args.channels) - 1)
        cfg = SegConfig(size=args.size, context=args.context, channels=args.channels, strides=strides)
        tc = SegTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                         samples_per_epoch=args.samples_per_epoch, max_minutes=args.max_minutes,
                         temporal_sigma=DEFAULT_TEMPORAL_SIGMA if args.temporal_sigma is None else args.temporal_sigma)
    except ValueError as e:
        from ..errors import DC2Error

        raise DC2Error(f"bad training option: {e}") from e
    progress = Progress(args.progress_format)
    try:
        res = train_segmentation(args.data, args.out, config=cfg, train=tc, overwrite=args.overwrite,
                                 device=resolve_device(args.device), progress=progress)
    finally:
        progress.close()
    print(json.dumps({"best": str(res.best_path), "best_epoch": res.best_epoch, "val": res.val, "test": res.test,
                      "seconds": round(res.seconds, 1)}, indent=2))
    return 0
