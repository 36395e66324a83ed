"""`dc2 train`: train a motion network on tracked sweeps listed in DATA/manifest.csv."""
from __future__ import annotations

import argparse

from ..options import NONNEG_INT, POS_FLOAT, POS_INT, argparse_type, device_name

NAME = "train"
HELP = "train a DC2-Net motion model on tracked sweeps (a dataset folder with manifest.csv)"
DESCRIPTION = """Train a DC2-Net (or ablation / baseline) motion model.

DATA/manifest.csv lists the sweeps (columns case, patient, split, path; split = train, val
or test). Validation runs every epoch on the val sweeps (trajectory drift); the run folder
keeps best.safetensors (lowest validation drift rate), last.safetensors, metrics.csv and
last.pt for --resume. Under torchrun, training is data-parallel (DDP). The models record the
train and val sweeps (case names and files) and, with --init, the base model (path, SHA-256,
provenance); their training-range warnings then cover the base's ranges and the new data's."""


def configure(p: argparse.ArgumentParser) -> None:
    from ..progress import add_progress_argument

    p.add_argument("--data", required=True, help="dataset folder holding manifest.csv")
    p.add_argument("--out", required=True, help="run folder (created; with --resume, continued)")
    p.add_argument("--preset", choices=("paper", "small"), default="small", help="configuration preset (default small)")
    p.add_argument("--config", help="TOML file with [model], [train], [preprocess] tables over the preset")
    p.add_argument("--epochs", type=POS_INT, help="number of epochs (overrides the preset)")
    p.add_argument("--method", help="dc2net, dclnet, resnext, cnn3d_n2 or a baseline name")
    p.add_argument("--batch-size", type=POS_INT, help="segments per step")
    p.add_argument("--lr", type=POS_FLOAT, help="initial learning rate")
    p.add_argument("--seed", type=NONNEG_INT, help="random seed")
    p.add_argument("--init", help="start from this model file (fine-tuning); its N, S and preprocessing are kept")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    p.add_argument("--device", type=argparse_type(device_name), default="cpu", help="cpu (default), cuda, cuda:1, auto")
    p.add_argument("--threads", type=POS_INT, help="CPU threads for torch")
    p.add_argument("--cache", action="store_true", help="cache preprocessed frames as .npy in the run folder")
    add_progress_argument(p)


def resume_config(saved: dict):
    """The :class:`Config` of a run folder's ``config.json``; a run started before
    ``precise_bn_batches`` / ``mirror_aug`` existed resumes as it began, without them."""
    from ..config import Config

    saved = {**saved, "train": {"precise_bn_batches": 0, "mirror_aug": 0.0, **saved.get("train", {})}}
    return Config.from_dict(saved)


def run(args) -> int:
    import json
    import os
    from pathlib import Path

    from ..config import Config, preset
    from ..errors import DC2Error, OutputExistsError
    from ..progress import Progress
    from ..runtime import setup_torch

    out = Path(args.out)
    first_rank = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 owns the folder
    if first_rank and not args.resume and out.exists() and any(out.iterdir()):
        raise OutputExistsError("run folder exists and is not empty; use --resume to continue it or choose "
                                "another --out", path=out)
    setup_torch(args.threads)
    if args.resume:
        if not (out / "last.pt").is_file():
            raise DC2Error("--resume: no last.pt in the run folder", path=out)
        cfg = resume_config(json.loads((out / "config.json").read_text())["config"])
    else:
        cfg = Config.from_toml(args.config, preset=args.preset) if args.config else preset(args.preset)
        train = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                                   ("seed", args.seed)) if v is not None}
        model = {"method": args.method} if args.method else {}
        if train.get("batch_size") is not None and cfg.train.cases_per_batch > train["batch_size"]:
            train["cases_per_batch"] = max(1, train["batch_size"] // 2)
        try:
            cfg = cfg.override(model=model, train=train)
        except (TypeError, ValueError) as e:
            raise DC2Error(f"bad training options: {e}") from e
        if args.init:
            from ..checkpoint import read_model_file

            meta, _ = read_model_file(args.init)
            init_cfg = Config.from_dict(meta["config"])
            cfg = Config(preset=cfg.preset, model=init_cfg.model, train=cfg.train, preprocess=init_cfg.preprocess)
    if args.epochs is not None and args.resume:
        cfg = cfg.override(train={"epochs": args.epochs})
    progress = Progress(args.progress_format)
    from ..training.data import load_cases
    from ..training.trainer import Trainer

    cases = load_cases(args.data, cfg, cache_dir=(out / "cache") if args.cache else None, progress=progress)
    train_cases = [c for c in cases if c.split == "train"]
    val_cases = [c for c in cases if c.split == "val"]
    if not val_cases:
        progress.message("no split=val sweeps: the best model is chosen by training loss")
    # Every sweep read, with its file (dc2 evaluate compares them with the cases it scores).
    from ..io.manifest import read_manifest
    from ..provenance import manifest_records

    seen = manifest_records([r for r in read_manifest(args.data) if r["split"] in ("train", "val")], args.data)
    trainer = Trainer(cfg, train_cases, val_cases, out, device=args.device, resume=args.resume,
                      init=None if args.resume else args.init, progress=progress,
                      data_description=str(Path(args.data).resolve()), extra_provenance={"cases": seen})
    res = trainer.fit()
    progress.close()
    if trainer.rank == 0:
        progress.message(f"done: {res.epochs_done} epochs, best validation score {res.best_metric:.4g}; "
                         f"model {out / 'best.safetensors'}")
    return 0
