"""The reconstruction chain in one call: sweep in; volume, segmentation, trajectory, report out.

    read_sweep -> estimator.predict (sensorless) or the sweep's tracking (tracked)
    -> integrate (frame_to_world) -> compound (volume) -> segmentation on the same grid
    -> evaluate (when a sensorless input carries tracking) -> write (report.json last)

:func:`reconstruct` (``dc2 reconstruct``, ``dc2 batch``, the demo, the Slicer module) and
:func:`compound_sweep` (``dc2 compound``) share every stage but the trajectory, one
:class:`dc2core.options.Options` (so one set of defaults), one report schema and one writer
(:mod:`dc2core.report`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DC2Error
from .options import Options
from .progress import Progress
from .sweep import Sweep

__all__ = ["Reconstruction", "reconstruct", "compound_sweep"]


@dataclass
class Reconstruction:
    """What :func:`reconstruct` and :func:`compound_sweep` return.

    Attributes:
        volume: the compounded :class:`~dc2core.compounding.Volume` (image, coverage, grid).
        segmentation: (nz, ny, nx) uint8 labelmap on ``volume.grid`` (1 = prostate), or None.
        poses: (T, 4, 4) frame_to_world used (estimated, or the tracking), mm.
        motion: (T-1, 6) estimated inter-frame motion [mm, deg]; None for a tracked reconstruction.
        report: JSON-serialisable summary (what ``report.json`` holds, see :mod:`dc2core.report`).
        out_dir: where the outputs were written, or None.
        files: {role: file name} of the written outputs.
        estimate: the estimator's full :class:`~dc2core.estimators.MotionEstimate` (sensorless only).
    """

    volume: Any
    segmentation: np.ndarray | None
    poses: np.ndarray
    motion: np.ndarray | None
    report: dict
    out_dir: Path | None = None
    files: dict = field(default_factory=dict)
    estimate: Any = None


class _Clock:
    """Named stage timings (s) for ``report["timings_s"]``."""

    def __init__(self):
        self.t_start = time.perf_counter()
        self.timings: dict[str, float] = {}

    def stage(self, name: str, t0: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    def total(self) -> dict:
        self.timings["total"] = time.perf_counter() - self.t_start
        return self.timings


def _options(options: Options | None, overrides: dict) -> Options:
    opts = options if options is not None else Options()
    if not isinstance(opts, Options):
        raise DC2Error(f"options must be a dc2core.options.Options, got {type(opts).__name__}")
    return opts.with_(**overrides) if overrides else opts


def _as_sweep(sweep_or_path, masks, opts: Options, poses_csv=None) -> Sweep:
    """A Sweep (with its imaging field) from a Sweep or a path; ``masks``: "auto" (found beside
    the input), a path, an array, or None (no masks)."""
    sweep = _read(sweep_or_path, masks, opts, poses_csv)
    if sweep.field is None:  # found once, so the network, the compounder and the segmentation agree
        from .field import detect_field

        sweep = sweep.with_(field=detect_field(sweep.frames, path=sweep.meta.get("source")))
    return sweep


def _read(sweep_or_path, masks, opts: Options, poses_csv=None) -> Sweep:
    from .io import read_sweep

    if isinstance(sweep_or_path, Sweep):
        sweep = sweep_or_path
        if masks is None:
            return sweep.with_(masks=None)
        if isinstance(masks, str) and masks == "auto":
            return sweep
        if isinstance(masks, (str, Path)):
            return sweep.with_(masks=read_sweep(masks, masks=None).frames)
        return sweep.with_(masks=np.asarray(masks))
    if masks is not None and not isinstance(masks, (str, Path)):
        raise DC2Error("masks for a sweep file must be 'auto', a path or None (arrays go with a Sweep)")
    kw = {"spacing": opts.pixel_spacing} if opts.pixel_spacing else {}
    if poses_csv is not None:
        kw["poses_csv"] = poses_csv
    return read_sweep(sweep_or_path, masks=masks, **kw)


def _volume_and_segmentation(sweep, poses, opts: Options, clock: _Clock, progress):
    """The volume, and the segmentation on its grid. The segmentation network needs no
    trajectory: where a core is free it runs in a background thread while the volume is
    compounded, after the compiled kernels are loaded (so that loading does not compete with it
    for the GIL); its probabilities are posed on the grid afterwards."""
    from .compounding import compound
    from .compounding.engine import warm_up
    from .runtime import freeze_imports
    from .segmentation.volume import spare_core, start_segmentation

    cfg = opts.compound_config()
    t0 = time.perf_counter()
    warm_up()
    freeze_imports()  # numba's typing and lowering registries, now loaded
    clock.stage("compound", t0)
    t0 = time.perf_counter()
    pending = start_segmentation(sweep, mode=opts.segmentation, model=opts.segmentation_model, device=opts.device,
                                 background=spare_core(), progress=progress)
    started = time.perf_counter() - t0
    progress.stage("compound")
    t0 = time.perf_counter()
    volume = compound(sweep, poses, config=cfg, progress=progress)
    clock.stage("compound", t0)
    seg = pending.on_grid(poses, volume.grid, max_memory_gb=cfg.max_memory_gb, progress=progress)
    if seg.labelmap is not None:
        clock.timings["segmentation"] = started + seg.seconds  # the wall time it adds to the volume's
        if pending.background:
            clock.timings["segmentation_network_during_compound"] = pending.network_seconds
    if seg.note:
        progress.message(seg.note)
    return volume, seg, cfg


def _finish(rec: Reconstruction, sweep, opts: Options, out_dir, clock: _Clock, progress, **write) -> Reconstruction:
    rec.report["timings_s"] = clock.total()
    if out_dir is not None:
        from .report import write_outputs

        progress.stage("write")
        rec.files = write_outputs(rec, sweep, out_dir, fmt=opts.fmt, overwrite=opts.overwrite, **write)
        rec.out_dir = Path(out_dir)
    progress.close()
    return rec


def _refuse_existing(out_dir, opts: Options) -> None:
    if out_dir is not None:
        from .io.outputs import check_new_path

        check_new_path(out_dir, overwrite=opts.overwrite)  # refuse before any work


def estimate_trajectory(sweep: Sweep, estimator, *, anchor: str = "frame0", progress=None):
    """Sensorless trajectory of ``sweep``: (poses (T, 4, 4) frame_to_world mm, MotionEstimate).

    The sweep's tracking (if any) is withheld from the estimator; with ``anchor="first-pose"`` it
    only places the first frame.
    """
    from .geometry import integrate

    sweep.require_frames(2, why="sensorless reconstruction")
    first = sweep.require_poses(why="--anchor first-pose")[0] if anchor == "first-pose" else np.eye(4)
    est = estimator.predict(sweep.with_(poses=None), progress=progress)
    return integrate(est.motions, anchor=first), est


def reconstruct(sweep_or_path, options: Options | None = None, *, masks="auto", out_dir=None,
                progress: Progress | None = None, **overrides) -> Reconstruction:
    """Reconstruct a sweep without its tracking: the motion is estimated from the images.

    Args:
        sweep_or_path: a :class:`Sweep` or a path :func:`dc2core.read_sweep` takes.
        options: a :class:`dc2core.options.Options` (default: the product's defaults).
        masks: per-frame prostate masks: "auto" (found beside the input), a path, a (T, H, W) array
            (with a Sweep), or None (none: the segmentation network predicts them).
        out_dir: write the outputs there (staged, renamed when complete); None = in memory only.
        progress: a :class:`Progress` (default silent).
        **overrides: any :class:`Options` field, e.g. ``model="my.safetensors"``, ``fmt="nrrd"``.

    Returns:
        :class:`Reconstruction`; with tracking in the input, ``report["metrics_vs_tracking"]``
        holds the paper's metrics (:func:`dc2core.evaluation.evaluate_sweep`).
    """
    from .estimators import load_estimator

    opts = _options(options, overrides)
    _refuse_existing(out_dir, opts)
    progress = progress or Progress("none")
    clock = _Clock()
    progress.stage("read")
    t0 = time.perf_counter()
    sweep = _as_sweep(sweep_or_path, masks, opts)
    sweep.require_frames(2, why="sensorless reconstruction")
    clock.stage("read", t0)

    t0 = time.perf_counter()
    estimator = load_estimator(opts.model, device=opts.device, stride=opts.stride, batch_size=opts.batch_size)
    clock.stage("load_model", t0)
    t0 = time.perf_counter()
    poses, est = estimate_trajectory(sweep, estimator, anchor=opts.anchor, progress=progress)
    clock.stage("motion", t0)
    for w in est.warnings:
        progress.message(f"warning: {w}")

    volume, seg, cfg = _volume_and_segmentation(sweep, poses, opts, clock, progress)
    from .report import base_report

    description = estimator.describe()
    report = base_report("reconstruct", sweep, poses, volume, seg, cfg,
                         list(est.warnings) + ([seg.note] if seg.note else []))
    report.update(trajectory="estimated", anchor=opts.anchor, motion_estimator=description,
                  note="Motion estimated from the images alone (the input's tracking, if any, is used only for "
                       "the metrics)." + (" The bundled model was trained on simulated transrectal sweeps only "
                                          "(see dc2core/weights/README.md)." if description.get("bundled") else ""))
    if opts.evaluate and sweep.poses is not None:
        from .evaluation import evaluate_sweep

        t0 = time.perf_counter()
        m = evaluate_sweep(sweep, est.params, masks_pred=seg.per_frame, largest_component=seg.source == "predicted")
        if seg.per_frame is not None and sweep.masks is not None:
            m["segmentation_reference"] = "given masks posed with the tracked trajectory"
            m["segmentation_evaluated"] = f"{seg.source} masks posed with the estimated trajectory"
        report["metrics_vs_tracking"] = m
        clock.stage("evaluate", t0)
    rec = Reconstruction(volume=volume, segmentation=seg.labelmap, poses=poses, motion=est.params, report=report,
                         estimate=est)
    return _finish(rec, sweep, opts, out_dir, clock, progress, trajectory=True)


def compound_sweep(sweep_or_path, options: Options | None = None, *, masks="auto", poses_csv=None, out_dir=None,
                   progress: Progress | None = None, **overrides) -> Reconstruction:
    """Reconstruct a tracked sweep from its own poses (what PLUS and SlicerIGT do; no network for
    the motion).

    Args as :func:`reconstruct`, plus ``poses_csv``: a per-frame frame_to_world CSV that replaces the
    file's poses. Writes volume, coverage, segmentation and report.json.

    Raises:
        SweepError: the sweep has no tracking.
    """
    from .errors import SweepError
    from .report import base_report

    opts = _options(options, overrides)
    _refuse_existing(out_dir, opts)
    progress = progress or Progress("none")
    clock = _Clock()
    progress.stage("read")
    t0 = time.perf_counter()
    sweep = _as_sweep(sweep_or_path, masks, opts, poses_csv=poses_csv)
    clock.stage("read", t0)
    if sweep.poses is None:
        raise SweepError("compound needs tracked poses, and this sweep has no tracking "
                         "(use `dc2 reconstruct` for untracked sweeps, or pass --poses-csv)",
                         path=sweep.meta.get("source"))
    volume, seg, cfg = _volume_and_segmentation(sweep, sweep.poses, opts, clock, progress)
    report = base_report("compound", sweep, sweep.poses, volume, seg, cfg, [seg.note] if seg.note else [])
    report.update(trajectory="tracked", pose_source=sweep.meta.get("pose_source", "the input's tracking"))
    rec = Reconstruction(volume=volume, segmentation=seg.labelmap, poses=sweep.poses, motion=None, report=report)
    return _finish(rec, sweep, opts, out_dir, clock, progress, coverage=True, trajectory=False)
