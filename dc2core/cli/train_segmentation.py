"""dc2 train-segmentation: train the per-frame prostate segmentation network."""
from __future__ import annotations

from ..options import NONNEG_FLOAT, NONNEG_INT, POS_FLOAT, POS_FLOAT_PAIR, POS_INT, argparse_type, device_name

NAME = "train-segmentation"
HELP = "train the 2D prostate segmentation network on a masked (e.g. simulated) dataset"
DESCRIPTION = (
    "Train a small MONAI UNet that segments the prostate in each frame (neighbouring frames as extra "
    "channels). DIR/manifest.csv lists the sweeps (case, patient, split, path, mask_path). The best "
    "epoch by validation Dice (pooled per patient) is written to RUN/best.safetensors; RUN/metrics.json "
    "holds the history and the val/test Dice. Copy best.safetensors to "
    "dc2core/weights/prostate_seg.safetensors to make it the bundled model. With --init MODEL, "
    "fine-tune that model (e.g. the bundled one) instead: its architecture and weights are kept."
)
#: The architecture options and the SegConfig field each one sets (taken from --init's file when given).
ARCH_FLAGS = (("--size", "size"), ("--context", "context"), ("--context-step", "context_step"), ("--channels", "channels"),
              ("--texture-mm", "texture_mm"))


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
    p.add_argument("--init", metavar="MODEL", default=None,
                   help="start from this segmentation model file (fine-tuning); its architecture (size, "
                        "context, channels, ...) and weights are kept")
    p.add_argument("--size", type=POS_INT, default=None,
                   help="frames are resized to SIZE x SIZE (default 96; with --init, the model's)")
    p.add_argument("--context", type=NONNEG_INT, default=None,
                   help="neighbouring frames each side as extra channels (default 1: frames t-1, t, t+1; "
                        "with --init, the model's)")
    p.add_argument("--context-step", type=POS_INT, default=None, metavar="FRAMES",
                   help="frames between those neighbours (default 1, adjacent frames; e.g. --context 2 "
                        "--context-step 3: t-6, t-3, t, t+3, t+6; with --init, the model's)")
    p.add_argument("--channels", type=_ints, default=None,
                   help="UNet widths per level, comma-separated (default 16,32,64,128,256; with --init, the model's)")
    p.add_argument("--texture-mm", type=POS_FLOAT_PAIR, default=None, metavar="SMOOTH,WINDOW",
                   help="one more input channel: the centre frame's tissue texture at native resolution (the "
                        "local standard deviation over WINDOW mm of log(1 + gray level) smoothed over SMOOTH mm; "
                        "e.g. 1,2; docs/segmentation.md); default: none (with --init, the model's)")
    p.add_argument("--batch-size", type=POS_INT, default=16)
    p.add_argument("--lr", type=POS_FLOAT, default=1e-3, help="Adam learning rate (cosine-decayed)")
    p.add_argument("--samples-per-epoch", type=POS_INT, default=None, help="frames per epoch (default: all training frames)")
    p.add_argument("--temporal-sigma", type=POS_FLOAT, default=None,
                   help="Gaussian sigma (frames) of the smoothing used when validating (default: the inference default)")
    p.add_argument("--max-minutes", type=POS_FLOAT, default=None,
                   help="stop after the epoch that passes this wall time (the best epoch so far is kept)")
    p.add_argument("--seed", type=NONNEG_INT, default=0)
    import argparse

    from ..segmentation.augment import AugmentConfig

    on = lambda v: "on" if v else "off"  # noqa: E731
    p.add_argument("--gland-contrast", action=argparse.BooleanOptionalAction, default=AugmentConfig.gland_contrast,
                   help="augmentation: scale the intensity inside the (soft-edged) true mask by a random factor, "
                        f"darker or brighter than the surroundings (default {on(AugmentConfig.gland_contrast)})")
    p.add_argument("--rim-attenuation", action=argparse.BooleanOptionalAction, default=AugmentConfig.rim_attenuation,
                   help="augmentation: pull the bright rim just outside the true mask (the capsule line) towards "
                        f"the local background (default {on(AugmentConfig.rim_attenuation)})")
    p.add_argument("--texture-contrast", action=argparse.BooleanOptionalAction,
                   default=AugmentConfig.texture_contrast,
                   help="augmentation, models with --texture-mm: scale the texture channel inside the true mask by a "
                        f"random factor, steadier or rougher than the surroundings (default "
                        f"{on(AugmentConfig.texture_contrast)})")
    p.add_argument("--zoom", type=NONNEG_FLOAT, default=AugmentConfig.zoom, metavar="Z",
                   help=f"augmentation: random zoom in [1 - Z, 1 + Z] (default {AugmentConfig.zoom})")
    p.add_argument("--shift", type=NONNEG_FLOAT, default=AugmentConfig.shift, metavar="F",
                   help="augmentation: random shift of up to F of the half-width along each axis "
                        f"(default {AugmentConfig.shift})")
    p.add_argument("--depth-ramp", type=NONNEG_FLOAT, default=AugmentConfig.ramp, metavar="R",
                   help="augmentation: a gain ramp with depth, from 1 - r/2 at the top to 1 + r/2 at the bottom, "
                        f"r uniform in [-R, R] (a badly set TGC; default {AugmentConfig.ramp})")
    p.add_argument("--blur", type=NONNEG_FLOAT, default=AugmentConfig.p_blur, metavar="P",
                   help="augmentation: with probability P, blur the frames by a Gaussian wider laterally than "
                        f"axially, as a lower-frequency probe would (default {AugmentConfig.p_blur}: off; the bundled "
                        "model was trained with 0.5)")
    p.add_argument("--field-cut", type=NONNEG_FLOAT, default=AugmentConfig.p_cut, metavar="P",
                   help="augmentation: with probability P, set the frame and the mask to 0 beyond an arc that "
                        "crosses the gland, as an imaging depth too shallow for it would (default "
                        f"{AugmentConfig.p_cut}: off)")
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
    from ..segmentation.augment import AugmentConfig
    from ..segmentation.predict import DEFAULT_TEMPORAL_SIGMA
    from ..segmentation.train import SegTrainConfig, train_segmentation

    try:
        cfg = None if args.init else _config(SegConfig, args)
        tc = SegTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                         samples_per_epoch=args.samples_per_epoch, max_minutes=args.max_minutes,
                         temporal_sigma=DEFAULT_TEMPORAL_SIGMA if args.temporal_sigma is None else args.temporal_sigma,
                         augment=AugmentConfig(gland_contrast=args.gland_contrast, rim_attenuation=args.rim_attenuation,
                                               texture_contrast=args.texture_contrast,
                                               zoom=args.zoom, shift=args.shift, ramp=args.depth_ramp,
                                               p_blur=args.blur, p_cut=args.field_cut))
    except ValueError as e:
        from ..errors import DC2Error

        raise DC2Error(f"bad training option: {e}") from e
    start = _init_config(args) if args.init else None  # a bad file or a disagreeing flag: exit 2, before any data
    progress = Progress(args.progress_format)
    if start is not None:
        progress.message(f"fine-tuning {args.init} (size {start.size}, context {start.context}, "
                         f"channels {','.join(map(str, start.channels))})")
    try:
        res = train_segmentation(args.data, args.out, config=cfg, train=tc, init=args.init,
                                 overwrite=args.overwrite, device=resolve_device(args.device), progress=progress)
    finally:
        progress.close()
    print(json.dumps({"best": str(res.best_path), "best_epoch": res.best_epoch, "val": res.val, "test": res.test,
                      "seconds": round(res.seconds, 1)}, indent=2))
    return 0


def _config(SegConfig, args):
    """The SegConfig of a run from scratch: the flags given, SegConfig's defaults for the others."""
    given = {field: getattr(args, field) for _, field in ARCH_FLAGS if getattr(args, field) is not None}
    if "channels" in given:
        given["strides"] = (2,) * (len(given["channels"]) - 1)
    return SegConfig(**given)


def _init_config(args):
    """The --init file's SegConfig; DC2Error if the file is unusable or an architecture flag disagrees."""
    from ..errors import DC2Error
    from ..segmentation.model import fine_tuning_start

    cfg = fine_tuning_start(args.init).config
    for flag, field in ARCH_FLAGS:
        given, have = getattr(args, field), getattr(cfg, field)
        if given is not None and given != have:
            show = lambda v: ",".join(map(str, v)) if isinstance(v, tuple) else str(v)  # noqa: E731
            raise DC2Error(f"{flag} {show(given)} disagrees with the --init model {args.init}, whose {field} is "
                           f"{show(have)}; the architecture comes from --init (drop {flag})")
    return cfg
