"""Training the segmentation network on a simulated (or any masked) dataset.

Dataset folder: ``DIR/manifest.csv`` with columns ``case, patient, split, path, mask_path``
(``split`` in train/val/test; paths relative to DIR or absolute), each sweep read with
``dc2core.io.read_sweep(path, masks=mask_path)``.

Loss: ``monai.losses.DiceCELoss`` (soft Dice + binary cross-entropy on the one logit);
Adam with a cosine learning-rate decay; augmentation from :mod:`.augment`. After every
epoch the model segments each validation sweep through the full inference path
(``predict_probabilities``, threshold 0.5; with its default mirrored pass since 2026-12-24,
session 17) and the Dice is pooled per patient; the epoch
with the best mean patient Dice is kept as ``best.safetensors``. Seeded: the same data,
seed and thread count give the same weights. Fine-tuning (``init=MODEL.safetensors``): the
network, its config and its weights come from that file (:func:`.model.fine_tuning_start`),
and every checkpoint written records it in ``provenance["init"]``.
"""
from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DC2Error, SweepError
from ..io.manifest import REQUIRED_COLUMNS, SPLITS
from ..io.manifest import read_manifest as _read_manifest
from .augment import AugmentConfig, apply_augment, sample_augment
from .frames import normalise_frames, resize_frames, resize_masks, stack_input, sweep_scale, texture_map
from .metrics import dice_counts, frame_dice, summarise
from .model import (SegConfig, SegmentationModel, fine_tuning_start, load_segmentation_model,
                    new_segmentation_model, save_segmentation_model)
from .predict import DEFAULT_TEMPORAL_SIGMA, predict_probabilities


MANIFEST_COLUMNS = REQUIRED_COLUMNS + ("mask_path",)


@dataclass(frozen=True)
class SegTrainConfig:
    """How the segmentation network is trained (the motion network's is ``dc2core.config.TrainConfig``)."""

    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-3
    min_lr: float = 1e-5
    seed: int = 0
    samples_per_epoch: int | None = None  # None = every training frame once
    temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA  # used for validation, as in inference
    max_minutes: float | None = None  # stop after the epoch that passes this wall time (best kept)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise ValueError(f"need epochs >= 1, batch_size >= 1, lr > 0; got {self.epochs}, {self.batch_size}, {self.lr}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"max_minutes must be > 0 or None, got {self.max_minutes}")
        if self.samples_per_epoch is not None and self.samples_per_epoch < 1:
            raise ValueError(f"samples_per_epoch must be >= 1 or None, got {self.samples_per_epoch}")


@dataclass
class SegTrainResult:
    """What a segmentation training run wrote and measured (``metrics.json`` holds the same)."""

    best_path: Path
    last_path: Path
    best_epoch: int
    history: list[dict[str, Any]]
    val: dict[str, float] | None
    test: dict[str, float] | None
    seconds: float


def read_manifest(data_dir: str | Path) -> list[dict]:
    """The dataset manifest (dc2core.io.manifest), which must also give each sweep's ``mask_path``."""
    rows = _read_manifest(data_dir, required=MANIFEST_COLUMNS)
    for r in rows:
        if not r["mask_path"]:
            raise SweepError(f"case {r['case']!r} has no mask_path: segmentation training needs masks",
                             path=Path(data_dir) / "manifest.csv")
    return rows


def _read(row):
    from ..io.manifest import read_row_sweep

    sweep = read_row_sweep(row, masks=row["mask_path"])
    if sweep.masks is None:
        raise SweepError("the sweep has no masks to train on", path=row["path"])
    return sweep


def add_provenance(path: str | Path, **extra: Any) -> Path:
    """Rewrite the checkpoint at ``path`` with ``extra`` added to its provenance; weights unchanged.

    For what is known only after a file was saved (``stopped_early``). Atomic, like every save.
    """
    model = load_segmentation_model(path)
    return save_segmentation_model(model, path, overwrite=True, provenance=extra)


def evaluate(model: SegmentationModel, sweeps: list, patients: list[str], *,
             temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA, threshold: float = 0.5) -> dict[str, float]:
    """Dice of ``model`` on masked sweeps, in the frames' own geometry, grouped by patient.

    Returns ``patient_dice`` (Dice pooled over each patient's frames, mean over patients),
    ``patient_frame_dice`` (mean per-frame Dice per patient, mean over patients) and
    ``frame_dice`` (mean over all frames whose truth is non-empty), plus the area jitter of
    the predictions and of the truth, and the excess jitter (``area_jitter(pred, reference=true)``).
    """
    from .predict import area_jitter

    per: dict[str, dict[str, list]] = {}
    jit_p, jit_t, jit_e = [], [], []
    for sweep, pat in zip(sweeps, patients):
        pred = predict_probabilities(model, sweep, temporal_sigma=temporal_sigma) >= threshold
        true = sweep.masks.astype(bool)
        rec = per.setdefault(pat, {"frame": [], "inter": [], "total": []})
        fd = frame_dice(pred, true)
        rec["frame"].extend(fd[true.reshape(true.shape[0], -1).any(axis=1)].tolist())
        i, t = dice_counts(pred, true)
        rec["inter"].append(i)
        rec["total"].append(t)
        jit_p.append(area_jitter(pred))
        jit_t.append(area_jitter(true))
        jit_e.append(area_jitter(pred, reference=true))
    out = summarise(per)
    out["jitter_pred"] = float(np.mean(jit_p)) if jit_p else float("nan")
    out["jitter_true"] = float(np.mean(jit_t)) if jit_t else float("nan")
    out["jitter_excess"] = float(np.mean(jit_e)) if jit_e else float("nan")
    return out


def train_segmentation(data_dir: str | Path, out_dir: str | Path, *, config: SegConfig | None = None,
                       train: SegTrainConfig | None = None, init: str | Path | None = None,
                       overwrite: bool = False, device="cpu", progress=None) -> SegTrainResult:
    """Train on ``data_dir``'s train split, select on val, report on test; write ``out_dir``.

    ``out_dir`` receives ``best.safetensors``, ``last.safetensors`` and ``metrics.json``
    (config, per-epoch history, val/test Dice, time, machine). ``init``: a segmentation model
    file to fine-tune instead of starting from random weights; its config is used (``config``
    must then be None or the same), and a bad file is refused before any sweep is read.
    """
    from ..io.outputs import check_new_path

    check_new_path(out_dir, overwrite=overwrite)
    if init is not None:
        fine_tuning_start(init, config=config)  # ModelError now, not after loading the data
    rows = read_manifest(data_dir)
    if progress is not None:
        progress.stage("load", total=len(rows))
    splits: dict[str, list] = {s: [] for s in SPLITS}
    for k, r in enumerate(rows):
        splits[r["split"]].append((r["patient"], _read(r)))
        if progress is not None:
            progress.update(k + 1, len(rows))
    if not splits["train"]:
        raise SweepError("the manifest has no split=train sweeps", path=Path(data_dir) / "manifest.csv")
    return train_on_sweeps(splits["train"], splits["val"], splits["test"], out_dir, config=config, train=train,
                           init=init, overwrite=overwrite, device=device, progress=progress,
                           data=str(Path(data_dir).resolve()))


def train_on_sweeps(train_set: list, val_set: list, test_set: list, out_dir: str | Path, *,
                    config: SegConfig | None = None, train: SegTrainConfig | None = None,
                    init: str | Path | None = None, overwrite: bool = False, device="cpu", progress=None,
                    data: str = "in-memory sweeps") -> SegTrainResult:
    """The training run on ``[(patient, Sweep with masks), ...]`` lists (val/test may be empty);
    ``init`` as in :func:`train_segmentation`."""
    from ..io.outputs import check_new_path
    from ..runtime import setup_torch

    setup_torch()  # the project's torch settings (threads, denormals) before any data is touched
    tc = train or SegTrainConfig()
    out = check_new_path(out_dir, overwrite=overwrite)
    start = None if init is None else fine_tuning_start(init, config=config)
    cfg = start.config if start is not None else (config or SegConfig())
    if cfg.members != 1:
        raise ValueError(f"a run trains one network (config members {cfg.members}); train the members apart and "
                         "combine them with dc2 ensemble-segmentation")
    _check_sets(train_set, val_set, test_set)
    t_start = time.perf_counter()
    cache = _cache([s for _, s in train_set], cfg)
    index = _frame_index(cache)
    run = _start(cfg, tc, len(index), device, start)
    out.mkdir(parents=True, exist_ok=True)
    prov = _provenance(data, train_set, val_set, len(index), tc, run.torch.get_num_threads())
    if start is not None:  # also in metrics.json, not only in the model files
        prov["init"] = start.provenance["init"]
    ckpt = _Checkpoints(out / "best.safetensors", out / "last.safetensors", prov)
    history = _fit(run, cache, index, val_set, ckpt, cfg, tc, t_start, progress)
    test = _test(ckpt.best_path, test_set, tc, run.dev)
    seconds = time.perf_counter() - t_start
    _write_metrics(out / "metrics.json", {
        "config": cfg.to_dict(), "train": {**asdict(tc)}, "provenance": ckpt.provenance,
        "best_epoch": ckpt.best_epoch, "val": ckpt.best_val, "test": test, "seconds": seconds, "history": history})
    return SegTrainResult(best_path=ckpt.best_path, last_path=ckpt.last_path, best_epoch=ckpt.best_epoch,
                          history=history, val=ckpt.best_val, test=test, seconds=seconds)


def _check_sets(train_set: list, val_set: list, test_set: list) -> None:
    if not train_set:
        raise SweepError("no training sweeps")
    for _, sw in (*train_set, *val_set, *test_set):
        if sw.masks is None:
            raise SweepError("the sweep has no masks to train or evaluate on", path=sw.meta.get("source"))


# ---- data caching ---------------------------------------------------------------------------------

def _cache(sweeps: list, cfg: SegConfig):
    """Sweeps -> list of (x (T,S,S) float32 normalised, y (T,S,S) uint8, texture (T,S,S) float32 or
    None), normalised in chunks."""
    out = []
    for s in sweeps:
        scale = sweep_scale(s.frames, cfg, s.field)
        x = np.concatenate([resize_frames(normalise_frames(s.frames[i:i + 256], cfg, scale=scale), cfg.size)
                            for i in range(0, s.n_frames, 256)])
        tex = texture_map(s.frames, s.spacing, cfg, s.field) if cfg.texture_mm is not None else None
        out.append((x, resize_masks(s.masks, cfg.size), tex))
    return out


def _frame_index(cache: list) -> np.ndarray:
    """(N, 2) int64 (sweep k, frame t) of every cached training frame, in order."""
    return np.array([(k, t) for k, (x, *_) in enumerate(cache) for t in range(x.shape[0])], dtype=np.int64)


# ---- the run's state and the epoch loop -----------------------------------------------------------

@dataclass
class _Run:
    """Everything that changes from step to step: the network, its optimiser and the random streams."""

    torch: Any
    dev: Any
    model: SegmentationModel
    loss_fn: Any
    opt: Any
    sched: Any
    rng: np.random.Generator  # the frames' order each epoch
    gen: Any                  # torch.Generator of the augmentation
    per_epoch: int            # frames drawn per epoch
    steps_per_epoch: int


def _start(cfg: SegConfig, tc: SegTrainConfig, n_frames: int, device, start: SegmentationModel | None) -> _Run:
    """Seed everything from ``tc.seed`` (in this order: a run replays exactly) and build the optimiser;
    the network is ``start`` (fine-tuning) or a fresh one seeded from ``tc.seed``."""
    from monai.losses import DiceCELoss

    from ..runtime import setup_torch

    torch = setup_torch()
    torch.manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    dev = torch.device(device)
    model = start if start is not None else new_segmentation_model(cfg, seed=tc.seed)
    net = model.net.to(dev)
    loss_fn = DiceCELoss(sigmoid=True)
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
    per_epoch = tc.samples_per_epoch or n_frames
    steps_per_epoch = max(1, -(-per_epoch // tc.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=tc.epochs * steps_per_epoch, eta_min=tc.min_lr)
    return _Run(torch=torch, dev=dev, model=model, loss_fn=loss_fn, opt=opt, sched=sched, rng=rng, gen=gen,
                per_epoch=per_epoch, steps_per_epoch=steps_per_epoch)


def _fit(run: _Run, cache: list, index: np.ndarray, val_set: list, ckpt: "_Checkpoints", cfg: SegConfig,
         tc: SegTrainConfig, t_start: float, progress) -> list[dict[str, Any]]:
    """The epochs: train, validate, keep the checkpoints; stop early at the time limit. Returns the history."""
    val_sweeps = [s for _, s in val_set]
    val_patients = [p for p, _ in val_set]
    history: list[dict[str, Any]] = []
    for epoch in range(1, tc.epochs + 1):
        rec = _train_epoch(run, cache, index, cfg, tc, epoch, progress)
        val = evaluate(run.model, val_sweeps, val_patients, temporal_sigma=tc.temporal_sigma) if val_sweeps else None
        if val is not None:
            rec.update({f"val_{k}": v for k, v in val.items()})
        ckpt.keep(run.model, epoch, val)
        history.append(rec)
        if progress is not None:
            msg = f"epoch {epoch}: loss {rec['train_loss']:.4f}"
            if val is not None:
                msg += f", val patient Dice {rec['val_patient_dice']:.3f}, frame Dice {rec['val_frame_dice']:.3f}"
            progress.message(msg)
        if tc.max_minutes is not None and epoch < tc.epochs and time.perf_counter() - t_start > 60 * tc.max_minutes:
            ckpt.stopped_early(f"after epoch {epoch} of {tc.epochs}: time limit {tc.max_minutes} min")
            if progress is not None:
                progress.message(f"time limit reached: stopping after epoch {epoch} of {tc.epochs}")
            break
    return history


def _train_epoch(run: _Run, cache: list, index: np.ndarray, cfg: SegConfig, tc: SegTrainConfig, epoch: int,
                 progress) -> dict[str, Any]:
    """One epoch of optimiser steps on ``run.per_epoch`` frames; returns its history record."""
    torch, net = run.torch, run.model.net
    net.train()
    t0 = time.perf_counter()
    order = run.rng.permutation(len(index))
    if run.per_epoch > len(order):
        order = np.concatenate([order, run.rng.integers(0, len(index), run.per_epoch - len(order))])
    order = order[:run.per_epoch]
    losses = []
    if progress is not None:
        progress.stage(f"epoch {epoch}/{tc.epochs}", total=run.steps_per_epoch)
    texture = cfg.texture_mm is not None
    for step in range(run.steps_per_epoch):
        sel = index[order[step * tc.batch_size:(step + 1) * tc.batch_size]]
        xb = np.concatenate([stack_input(cache[k][0], t[None], cfg, cache[k][2]) for k, t in sel]).astype(np.float32)
        yb = np.stack([cache[k][1][t] for k, t in sel])[:, None].astype(np.float32)
        x, y = torch.from_numpy(xb), torch.from_numpy(yb)
        x, y = apply_augment(x, y, sample_augment(tc.augment, len(sel), run.gen, texture=texture), clip=cfg.clip,
                             texture=texture)
        run.opt.zero_grad(set_to_none=True)
        loss = run.loss_fn(net(x.to(run.dev)), y.to(run.dev))
        if not torch.isfinite(loss):
            raise DC2Error(f"training diverged at epoch {epoch} step {step + 1} (loss {loss.item()}); try a lower --lr")
        loss.backward()
        run.opt.step()
        run.sched.step()
        losses.append(loss.item())
        if progress is not None:
            progress.update(step + 1, run.steps_per_epoch, loss=round(float(np.mean(losses[-20:])), 4))
    return {"epoch": epoch, "train_loss": float(np.mean(losses)), "lr": float(run.opt.param_groups[0]["lr"]),
            "train_s": time.perf_counter() - t0}


# ---- selection and saving with provenance ---------------------------------------------------------

def _provenance(data: str, train_set: list, val_set: list, n_frames: int, tc: SegTrainConfig,
                threads: int) -> dict[str, Any]:
    """What every checkpoint of the run records about how it was made; ``frame_extent_mm``: the
    median (height, width) mm of the training frames, the scale the network learnt the gland at
    (the reference of the zoomed pass, ``dc2core.segmentation.predict.DEFAULT_ZOOM``)."""
    ext = np.median([[s.shape[0] * float(np.ravel(s.spacing)[1]), s.shape[1] * float(np.ravel(s.spacing)[0])]
                     for _, s in train_set], axis=0)
    return {
        "data": data, "n_train_sweeps": len(train_set), "n_train_patients": len({p for p, _ in train_set}),
        "n_train_frames": int(n_frames), "n_val_sweeps": len(val_set), "seed": tc.seed,
        "epochs": tc.epochs, "batch_size": tc.batch_size, "lr": tc.lr, "augment": asdict(tc.augment),
        "loss": "monai DiceCELoss(sigmoid=True)", "optimizer": "Adam + cosine",
        "torch_threads": threads, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "frame_extent_mm": [round(float(v), 2) for v in ext],
    }


@dataclass
class _Checkpoints:
    """``best.safetensors`` (the epoch with the best mean patient Dice on val; the last epoch
    without val) and ``last.safetensors``, with the provenance they carry."""

    best_path: Path
    last_path: Path
    provenance: dict[str, Any]
    best_score: float = -1.0
    best_epoch: int = 0
    best_val: dict[str, float] | None = None

    def keep(self, model: SegmentationModel, epoch: int, val: dict[str, float] | None) -> None:
        """Save ``last``, and ``best`` when ``val`` is a new best patient Dice or there is no val."""
        prov = {**self.provenance, "epoch": epoch}
        if val is None:
            self.best_epoch = epoch
            save_segmentation_model(model, self.best_path, overwrite=True, provenance=prov)
        elif val["patient_dice"] > self.best_score:
            self.best_score, self.best_epoch, self.best_val = val["patient_dice"], epoch, val
            save_segmentation_model(model, self.best_path, overwrite=True, provenance={**prov, "val": val})
        save_segmentation_model(model, self.last_path, overwrite=True, provenance=prov)

    def stopped_early(self, note: str) -> None:
        """Record ``note`` in the run's provenance and in both files already saved."""
        self.provenance["stopped_early"] = note
        for path in (self.best_path, self.last_path):
            add_provenance(path, stopped_early=note)


def _test(best_path: Path, test_set: list, tc: SegTrainConfig, dev) -> dict[str, float] | None:
    """The best model on the test split, with and without the temporal smoothing (None without a test split)."""
    if not test_set:
        return None
    best = load_segmentation_model(best_path, device=dev)
    sweeps = [s for _, s in test_set]
    patients = [p for p, _ in test_set]
    test = evaluate(best, sweeps, patients, temporal_sigma=tc.temporal_sigma)
    raw = evaluate(best, sweeps, patients, temporal_sigma=0.0)
    return {**test, **{f"no_smoothing_{k}": v for k, v in raw.items()}}


def _write_metrics(path: Path, summary: dict[str, Any]) -> None:
    from ..io.outputs import atomic_file

    with atomic_file(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
