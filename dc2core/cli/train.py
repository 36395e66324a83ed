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
    p.add_argument("--preset", choices=("paper", "small"), default=None, help="configuration preset (default small)")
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

    saved = {**saved, "train": {"precise_bn_batches": 0, "mirror_aug": 0.0, "freeze_bn": False,
                                **saved.get("train", {})}}
    return Config.from_dict(saved)


def _unstarted(out) -> bool:
    """A run folder that a start stopped before its first checkpoint (Ctrl-C while preprocessing): only
    DC2's ``config.json``, ``tb/`` and ``cache/``, no ``last.pt``; a new start may take it over."""
    from pathlib import Path

    out = Path(out)
    if not out.is_dir() or (out / "last.pt").exists():
        return False
    names = {f.name for f in out.iterdir()}
    return bool(names) and names <= {"config.json", "tb", "cache"}


def _fresh_config(args):
    """The :class:`Config` a new run of these options trains with."""
    from ..config import Config, preset
    from ..errors import DC2Error

    name = args.preset or "small"
    cfg = Config.from_toml(args.config, preset=name) if args.config else preset(name)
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
    return cfg


def _check_resumed_options(cfg, fresh, saved: dict, args, given: list[str], out) -> None:
    """A resumed run keeps its configuration: options given with --resume must give the same one
    (the run's own command again), or they would be ignored without a word."""
    from pathlib import Path

    from ..errors import DC2Error

    def flat(d, pre=""):
        return {k2: v2 for k, v in d.items() for k2, v2 in (flat(v, f"{pre}{k}.").items() if isinstance(v, dict)
                                                              else [(f"{pre}{k}", v)])}

    a, b = flat(cfg.to_dict()), flat(fresh.to_dict())
    diff = [k for k in sorted(set(a) | set(b)) if k != "train.epochs" and a.get(k) != b.get(k)]
    init = (saved.get("init") or {}).get("path")
    if args.init is not None and (init is None or Path(init).resolve() != Path(args.init).resolve()):
        diff.append(f"init ({init or 'none'})")
    if diff:
        shown = ", ".join(f"{k} {b[k]!r} (the run: {a.get(k)!r})" if k in b else k for k in diff[:4])
        raise DC2Error(f"--resume continues the run as it began (its config.json), and {', '.join(given)} would change "
                       f"it: {shown}{' ...' if len(diff) > 4 else ''}; resume with --epochs only, or start a new run "
                       "(another --out)", path=out)


def _check_resumed_data(saved: dict, seen: list[dict], data, out) -> None:
    """A resumed run trains on what it began with: the same dataset folder and train / val cases
    (their files and splits), or a model trained partly on other data would record only these, and
    ``dc2 evaluate`` would score sweeps it trained on as held out."""
    from pathlib import Path

    from ..errors import DC2Error

    now = str(Path(data).resolve())
    if saved.get("data") and saved["data"] != now:
        raise DC2Error(f"--resume: the run began on the dataset {saved['data']}, not {now}: resume it with that "
                       "--data, or start a new run", path=out)
    if "cases" not in saved:  # a run begun before config.json recorded its cases
        return

    def key(rows):
        return sorted((r["case"], r["split"], r["path"]) for r in rows)

    before, after = key(saved["cases"]), key(seen)
    if before != after:
        gone = sorted(set(before) - set(after))
        new = sorted(set(after) - set(before))
        diff = "; ".join(x for x in (
            ("no longer " + ", ".join(f"{c} ({s})" for c, s, _ in gone[:3]) + (" ..." if len(gone) > 3 else ""))
            if gone else "",
            ("now " + ", ".join(f"{c} ({s})" for c, s, _ in new[:3]) + (" ..." if len(new) > 3 else "")) if new else "")
            if x)
        raise DC2Error(f"--resume: the dataset's train / val cases differ from those the run began with ({diff}): "
                       "resume it on the manifest it began with, or start a new run", path=out)


def run(args) -> int:
    import json
    import os
    from pathlib import Path

    from ..errors import DC2Error, OutputExistsError
    from ..progress import Progress
    from ..runtime import setup_torch

    out = Path(args.out)
    first_rank = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 owns the folder
    if out.exists() and not out.is_dir():
        raise OutputExistsError("--out is a file, not a run folder: choose another --out", path=out)
    unstarted = _unstarted(out)
    if first_rank and not args.resume and out.exists() and any(out.iterdir()) and not unstarted:
        raise OutputExistsError("run folder exists and is not empty; use --resume to continue it or choose "
                                "another --out", path=out)
    if args.resume:
        if not (out / "last.pt").is_file():
            raise DC2Error("--resume: no last.pt in the run folder" + (
                " (the run stopped before its first checkpoint: start it again without --resume)" if unstarted
                else ""), path=out)
    elif first_rank and unstarted and (out / "config.json").is_file():
        (out / "config.json").unlink()  # DC2's own, of a start that wrote no checkpoint: this start's replaces it
    setup_torch(args.threads)
    if args.resume:
        saved = json.loads((out / "config.json").read_text())
        cfg = resume_config(saved["config"])
        given = [flag for flag, v in (("--preset", args.preset), ("--config", args.config), ("--method", args.method),
                                      ("--batch-size", args.batch_size), ("--lr", args.lr), ("--seed", args.seed),
                                      ("--init", args.init)) if v is not None]
        if given:  # the same command again with --resume is fine; options that would change the run are not
            _check_resumed_options(cfg, _fresh_config(args), saved, args, given, out)
    else:
        cfg = _fresh_config(args)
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
    if args.resume:
        _check_resumed_data(saved, seen, args.data, out)
    trainer = Trainer(cfg, train_cases, val_cases, out, device=args.device, resume=args.resume,
                      init=None if args.resume else args.init, progress=progress,
                      data_description=str(Path(args.data).resolve()), extra_provenance={"cases": seen})
    res = trainer.fit()
    progress.close()
    if trainer.rank == 0:
        score = "best validation score" if val_cases else "lowest training loss"
        progress.message(f"done: {res.epochs_done} epochs, {score} {res.best_metric:.4g}; model {out / 'best.safetensors'}")
    return 0
