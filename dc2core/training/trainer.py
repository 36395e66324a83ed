"""The training loop: Adam, step decay, case-wise batches, validation by trajectory drift,
best / last checkpoints, exact resume, DDP.

Run folder::

    config.json        the full Config and data description (written once)
    metrics.csv        one row per epoch (losses, lr, validation drift, speed)
    best.safetensors   the model with the lowest mean validation drift rate
    last.safetensors   the model at the end of the latest epoch
    last.pt            resume state (weights, optimizer, scheduler, epoch, step), every
                       ``checkpoint_every`` steps and at each epoch end
    tb/                TensorBoard scalars (when tensorboard is installed)

Reproducibility: initial weights come from ``torch.manual_seed(seed)``; the batch order of
an epoch from (seed, epoch); augmentation draws from (seed, epoch, step, rank). Resuming
at (epoch, step) therefore replays exactly what an uninterrupted run would have done.

DDP: under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is initialised (gloo on CPU,
nccl on CUDA), the network wrapped in DistributedDataParallel and each rank takes every
``world``-th case-wise batch; rank 0 validates and writes files.
"""
from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checkpoint import (MotionModel, load_resume_state, machine_description, read_model_file, save_model,
                          save_resume_state)
from ..errors import DC2Error, ModelError
from ..geometry import integrate
from .data import CaseBatcher, compute_label_scale, make_batch, mean_label, training_data_summary

CSV_COLUMNS = ("epoch", "lr", "loss", "mse", "corr", "margin", "val_final_drift_mm", "val_drift_rate_percent",
               "epoch_seconds", "samples_per_second")


@dataclass
class TrainResult:
    run_dir: Path
    best_metric: float
    epochs_done: int
    history: list


def drift_metrics(true_poses, pred_poses, spacing, frame_shape, roi=None) -> dict:
    """Final drift (mm, mean over the ROI corners) and drift rate (%) by :func:`dc2core.metrics.trajectory_metrics`."""
    from ..metrics import trajectory_metrics

    m = trajectory_metrics(true_poses, pred_poses, spacing=spacing, frame_shape=frame_shape, roi=roi)
    return {"final_drift_mm": float(m["final_drift_mm"]), "drift_rate_percent": float(m["drift_rate_percent"])}


def _dist_env():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def init_record(path, meta: dict) -> dict:
    """What a model fine-tuned from ``path`` (``dc2 train --init``, ``dc2 calibrate --base
    X.safetensors``) records as ``provenance["init"]``: the file's resolved path, its SHA-256, its
    own provenance (:func:`dc2core.provenance.model_file_record`, as ``dc2 train-segmentation
    --init`` records its base) and its ``training_data`` ranges."""
    from ..provenance import model_file_record

    rec = model_file_record(path, provenance=dict(meta.get("provenance") or {}))
    rec["training_data"] = dict(meta.get("training_data") or {})
    return rec


def merged_training_data(own: dict, base: dict | None) -> dict:
    """``training_data`` of a model fine-tuned from one with ``base`` ranges: each geometry range
    ([min, max] of :func:`~dc2core.training.data.training_data_summary`) the union of the base's and
    this run's, so its input warnings say "outside the training range" only for a sweep unlike any
    the weights were trained on (the fine-tuning starts from the base's weights and keeps its
    preprocessing and label scale). ``n_cases`` and ``n_segments`` stay this run's; ``fine_tuning``
    keeps this run's own ranges and ``init`` the base's."""

    def is_range(v):
        return isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)

    if not base:
        return own
    keys = [k for k in {**base, **own} if is_range(own.get(k)) or is_range(base.get(k))]
    out = dict(own)
    for k in keys:
        rs = [r for r in (own.get(k), base.get(k)) if is_range(r)]
        out[k] = [float(min(r[0] for r in rs)), float(max(r[1] for r in rs))]
    out["fine_tuning"] = {k: own[k] for k in keys if is_range(own.get(k))}
    out["init"] = {k: base[k] for k in keys if is_range(base.get(k))}
    return out


def init_head_bias(net, bias) -> bool:
    """Set the bias of the net's last 6-output linear layer to ``bias`` (6,); False if none."""
    import torch

    last = None
    for m in net.modules():
        if isinstance(m, torch.nn.Linear) and m.out_features == 6 and m.bias is not None:
            last = m
    if last is None:
        return False
    with torch.no_grad():
        last.bias.copy_(torch.as_tensor(np.asarray(bias, dtype=np.float32)))
    return True


class Trainer:
    """Train ``config`` on preprocessed cases (see :mod:`dc2core.training.data`).

    Args:
        config: a :class:`dc2core.config.Config`.
        train_cases, val_cases: lists of :class:`CaseData` (val may be empty).
        run_dir: output folder.
        device: "cpu", "cuda", ...
        resume: continue from ``run_dir/last.pt``.
        init: a model file to start from (fine-tuning); its label_scale is kept, the saved models
            record it as ``provenance["init"]`` (:func:`init_record`; a resumed run keeps it from
            ``config.json``) and their ``training_data`` ranges cover its own
            (:func:`merged_training_data`).
        progress: a :class:`dc2core.progress.Progress`.
        data_description: free text recorded in the provenance (dataset folder).
        extra_provenance: more keys for the saved models' provenance (e.g. ``dc2 calibrate``'s).
    """

    def __init__(self, config, train_cases, val_cases, run_dir, *, device="cpu", resume=False, init=None,
                 progress=None, data_description="", extra_provenance=None):
        from ..runtime import resolve_device, setup_torch

        self.torch = torch = setup_torch()
        if not train_cases:
            raise DC2Error("no training sweeps (split=train) in the data")
        self.cfg, self.train_cases, self.val_cases = config, train_cases, val_cases
        self.run_dir = Path(run_dir)
        self.rank, self.world, local = _dist_env()
        self.device = resolve_device(device)
        if self.world > 1:
            import torch.distributed as dist

            if self.device.type == "cuda":
                self.device = torch.device("cuda", local)
                torch.cuda.set_device(self.device)
            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.progress, self.data_description = progress, data_description
        self.extra_provenance = dict(extra_provenance or {})
        n = config.model.n_frames
        for c in train_cases + val_cases:
            if c.frames.shape[-1] != config.model.size or c.frames.shape[0] < n + 1:
                raise DC2Error(f"case {c.case}: frames {c.frames.shape} do not fit N={n}, S={config.model.size}")

        from ..losses import DC2Loss
        from ..models import build_model, use_channels_last

        torch.manual_seed(config.train.seed)
        self.net = build_model(config.model)
        self.label_scale = compute_label_scale(train_cases)
        # Start from the training set's mean motion (the "linear motion" baseline): the head's
        # bias is the mean normalised label, so the network learns the deviations from it.
        init_head_bias(self.net, mean_label(train_cases) / self.label_scale)
        self.init_record = None  # the --init model: path, SHA-256, provenance, training_data (init_record)
        if init is not None:
            meta, state = read_model_file(init)
            try:
                self.net.load_state_dict(state, strict=True)
            except RuntimeError as e:
                raise ModelError(f"--init model does not fit this network configuration: {e}", path=init) from e
            self.label_scale = np.asarray(meta["label_scale"], dtype=np.float64)
            self.init_record = init_record(init, meta)
        elif resume and (self.run_dir / "config.json").is_file():  # the run's --init, as its first start recorded
            self.init_record = json.loads((self.run_dir / "config.json").read_text()).get("init")
        self.net.to(self.device)
        self.channels_last = use_channels_last(config.model, self.device)
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last_3d)
        self.model = self.net
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.model = DDP(self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                             gradient_as_bucket_view=True)
        t = config.train
        self.loss_fn = DC2Loss(*t.loss_weights(config.model.method), margin=t.margin)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=t.lr)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=t.lr_decay_every, gamma=t.lr_decay)
        self.batcher = CaseBatcher([c.n_segments for c in train_cases], batch_size=t.batch_size,
                                   cases_per_batch=t.cases_per_batch, seed=t.seed, rank=self.rank, world=self.world)
        self.epoch, self.step, self.best, self.history = 0, 0, math.inf, []
        self.summary = merged_training_data(training_data_summary(train_cases),
                                            (self.init_record or {}).get("training_data"))
        if resume:
            self._resume()

    # -- state -----------------------------------------------------------------------------
    def _resume(self):
        st = load_resume_state(self.run_dir / "last.pt")
        self.net.load_state_dict(st["model"])
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["scheduler"])
        self.epoch, self.step, self.best = int(st["epoch"]), int(st["step"]), float(st["best"])
        self.torch.set_rng_state(st["torch_rng"])
        extra = st["extra"]
        self.label_scale = np.asarray(extra.get("label_scale", self.label_scale), dtype=np.float64)
        self.history = [r for r in extra.get("history", []) if r["epoch"] < self.epoch]
        if self.rank == 0:
            self._write_history_csv()

    def _save_resume(self):
        if self.rank != 0:
            return
        save_resume_state(self.run_dir / "last.pt", net=self.net, optimizer=self.opt, scheduler=self.sched,
                          epoch=self.epoch, step=self.step, best=self.best,
                          extra={"label_scale": self.label_scale.tolist(), "history": self.history})

    def _save_model(self, name, metrics):
        prov = {"data": self.data_description, "epochs": self.epoch + 1, "metrics": metrics,
                "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine_description(),
                "train_cases": [c.case for c in self.train_cases], "val_cases": [c.case for c in self.val_cases],
                "world_size": self.world, "device": str(self.device),
                **({"init": self.init_record} if self.init_record is not None else {}), **self.extra_provenance}
        save_model(self.run_dir / name, self.net, self.cfg, label_scale=self.label_scale,
                   training_data=self.summary, provenance=prov)

    def motion_model(self) -> MotionModel:
        """The network being trained, as a :class:`MotionModel` (eval mode while used)."""
        return MotionModel(net=self.net, config=self.cfg, label_scale=self.label_scale, device=self.device)

    # -- loop ------------------------------------------------------------------------------
    def validate(self) -> dict:
        """Mean final drift (mm) and drift rate (%) over the validation sweeps."""
        from ..estimators.learned import estimate_from_preprocessed

        if not self.val_cases:
            return {}
        self.net.eval()
        mm = self.motion_model()
        rows = []
        for c in self.val_cases:
            stride = min(self.cfg.train.val_stride, max(1, self.cfg.model.n_frames - 1))  # every gap covered
            motions = estimate_from_preprocessed(mm, c.frames, stride=stride, batch_size=32)
            pred = integrate(motions, anchor=c.poses[0])
            rows.append(drift_metrics(c.poses, pred, c.geometry.spacing, c.geometry.frame_shape,
                                     roi=c.geometry.roi_pixels))
        self._train_mode()
        return {"val_final_drift_mm": float(np.mean([r["final_drift_mm"] for r in rows])),
                "val_drift_rate_percent": float(np.mean([r["drift_rate_percent"] for r in rows]))}

    def precise_bn(self) -> int:
        """Recompute every BatchNorm's running mean/var over ``precise_bn_batches`` training batches.

        PyTorch's running statistics are an exponential average over the last few dozen
        batches; with case-wise batches (a few sweeps each) they follow whichever sweeps came
        last, and the evaluated network's output drifts from epoch to epoch with them (on the
        simulator: validation drift rate 24.9 % with the running statistics of one model,
        11.5 % with the same weights and precise statistics). Here each statistic is the plain
        mean over a set of un-augmented training batches, fixed for a given seed and epoch
        (Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021). Returns the number of
        batches used (0: nothing to do).
        """
        torch = self.torch
        k = self.cfg.train.precise_bn_batches
        bns = [m for m in self.net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        if k == 0 or not bns or self.cfg.train.freeze_bn:
            return 0
        t = self.cfg.train
        batcher = CaseBatcher([c.n_segments for c in self.train_cases], batch_size=t.batch_size,
                              cases_per_batch=t.cases_per_batch, seed=t.seed + 7919, rank=self.rank, world=self.world)
        batches = batcher.batches(self.epoch)[:k]
        momenta = [m.momentum for m in bns]
        was_training = self.net.training
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative average
        self.net.train()
        with torch.no_grad():
            for items in batches:
                x, _, _ = make_batch(self.train_cases, items, self.label_scale, self.cfg.model.n_frames,
                                     np.random.default_rng(0))
                x = torch.from_numpy(x).to(self.device)
                if self.channels_last:
                    x = x.contiguous(memory_format=torch.channels_last_3d)
                if self.device.type == "cuda":  # the activations validation and inference will see
                    with torch.autocast("cuda", dtype=torch.bfloat16):
                        self.net(x)
                else:
                    self.net(x)
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        self._train_mode() if was_training else self.net.eval()
        return len(batches)

    def _train_mode(self) -> None:
        """The network in training mode; with ``freeze_bn`` its BatchNorm layers stay in eval mode
        (normalising with, and keeping, the statistics they started with)."""
        self.net.train()
        if self.cfg.train.freeze_bn:
            for m in self.net.modules():
                if isinstance(m, self.torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()

    def train_step(self, x, y, case) -> tuple:
        torch = self.torch
        x = torch.from_numpy(x).to(self.device)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d)
        y = torch.from_numpy(y).to(self.device)
        case = torch.from_numpy(case).to(self.device)
        self.opt.zero_grad(set_to_none=True)
        if self.device.type == "cuda":
            with torch.autocast("cuda", dtype=torch.bfloat16):
                out = self.model(x)
            terms = self.loss_fn(out.motion.float(), out.features.float(), y, case)
        else:
            out = self.model(x)
            terms = self.loss_fn(out.motion, out.features, y, case)
        if not torch.isfinite(terms.total):
            raise DC2Error(f"training diverged: loss is {terms.total.item()} at epoch {self.epoch + 1}, "
                           f"step {self.step}; lower the learning rate")
        terms.total.backward()
        self.opt.step()
        return tuple(float(v) for v in (terms.total.detach(), terms.mse, terms.corr, terms.margin))

    def fit(self, *, max_steps: int | None = None) -> TrainResult:
        """Train until ``config.train.epochs`` (or ``max_steps`` optimisation steps in this call)."""
        t, n = self.cfg.train, self.cfg.model.n_frames
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.rank == 0 and not (self.run_dir / "config.json").exists():
            (self.run_dir / "config.json").write_text(json.dumps(
                {"config": self.cfg.to_dict(), "data": self.data_description, "label_scale": self.label_scale.tolist(),
                 "training_data": self.summary, **({"init": self.init_record} if self.init_record else {}),
                 # what it trains on, which a resumed run must still be given (dc2 train --resume checks)
                 **({"cases": self.extra_provenance["cases"]} if "cases" in self.extra_provenance else {})},
                indent=2))
        writer = None
        if self.rank == 0:
            try:
                from torch.utils.tensorboard import SummaryWriter

                writer = SummaryWriter(str(self.run_dir / "tb"))
            except ImportError:
                writer = None
        steps_here = 0
        self._train_mode()
        try:
            while self.epoch < t.epochs:
                batches = self.batcher.batches(self.epoch)
                if self.step >= len(batches):  # epoch complete in the resumed state
                    self.epoch, self.step = self.epoch + 1, 0
                    continue
                if self.progress is not None:
                    self.progress.stage(f"epoch {self.epoch + 1}/{t.epochs}", total=len(batches))
                t0, sums, count, samples = time.monotonic(), np.zeros(4), 0, 0
                while self.step < len(batches):
                    if max_steps is not None and steps_here >= max_steps:
                        return self._result()
                    items = batches[self.step]
                    rng = np.random.default_rng([t.seed, self.epoch, self.step, self.rank])
                    x, y, case = make_batch(self.train_cases, items, self.label_scale, n, rng,
                                            reverse_p=t.reverse_aug, intensity_aug=t.intensity_aug,
                                            mirror_p=t.mirror_aug)
                    sums += self.train_step(x, y, case)
                    count, samples, steps_here = count + 1, samples + len(items), steps_here + 1
                    self.step += 1
                    if self.progress is not None:
                        el = time.monotonic() - t0
                        left = el / count * ((len(batches) - self.step) + len(batches) * (t.epochs - self.epoch - 1))
                        self.progress.update(self.step, len(batches), loss=f"{sums[0] / count:.4f}",
                                             eta=time.strftime("%H:%M:%S", time.gmtime(left)))
                    if self.step % t.checkpoint_every == 0 and self.step < len(batches):
                        self._save_resume()
                self._end_epoch(sums / max(count, 1), time.monotonic() - t0, samples, writer)
        finally:
            if writer is not None:
                writer.close()
        return self._result()

    def _end_epoch(self, means, seconds, samples, writer):
        lr = self.opt.param_groups[0]["lr"]
        self.precise_bn()
        metrics = self.validate() if self.rank == 0 else {}
        row = {"epoch": self.epoch + 1, "lr": lr, "loss": means[0], "mse": means[1], "corr": means[2],
               "margin": means[3], "epoch_seconds": round(seconds, 2),
               "samples_per_second": round(samples * self.world / max(seconds, 1e-9), 2), **metrics}
        self.sched.step()
        if self.rank == 0:
            score = metrics.get("val_drift_rate_percent", means[0])
            if score < self.best or not (self.run_dir / "best.safetensors").exists():
                self.best = min(self.best, score)
                self._save_model("best.safetensors", row)
            self._save_model("last.safetensors", row)
            self.history.append({**row, "epoch": self.epoch})  # 0-based here, 1-based in the CSV
            self._write_history_csv()
            if writer is not None:
                for k, v in row.items():
                    if k != "epoch":
                        writer.add_scalar(k, v, self.epoch + 1)
            if self.progress is not None:
                val = f", val drift {metrics['val_final_drift_mm']:.2f} mm ({metrics['val_drift_rate_percent']:.1f} %)" \
                    if metrics else ""
                self.progress.message(f"epoch {self.epoch + 1}: loss {means[0]:.4f}{val}")
        self.epoch, self.step = self.epoch + 1, 0
        self._save_resume()
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def _write_history_csv(self):
        path = self.run_dir / "metrics.csv"
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, CSV_COLUMNS)
            w.writeheader()
            for r in self.history:
                w.writerow({**{k: r.get(k, "") for k in CSV_COLUMNS}, "epoch": r["epoch"] + 1})
        os.replace(tmp, path)

    def _result(self) -> TrainResult:
        return TrainResult(self.run_dir, self.best, self.epoch, list(self.history))
