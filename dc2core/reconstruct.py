"""The sensorless pipeline in one call: sweep in; volume, segmentation, trajectory out.

    read_sweep -> estimate_motion (DC2-Net, sliding windows, SE(3) averaging)
    -> integrate (frame_to_world) -> compound (volume) -> segmentation on the same grid
    -> write (NIfTI/NRRD/MHA, trajectory.csv, trajectory.igs.mha, report.json)

The CLI (`dc2 reconstruct`), the batch exporter (`dc2 batch`), the demo and the Slicer
module all call :func:`reconstruct`, so there is one set of defaults.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import geometry
from .errors import DC2Error
from .progress import Progress
from .sweep import Sweep

ANCHORS = ("frame0", "first-pose")
FORMATS = ("nii.gz", "nii", "nrrd", "mha")
#: Smallest voxel (mm) of the grid on which segmentations are compared in the evaluation.
EVAL_VOXEL_MM = 0.5


@dataclass
class Reconstruction:
    """What :func:`reconstruct` returns.

    Attributes:
        volume: the compounded volume (``image`` (nz, ny, nx) float32, ``coverage``, ``grid``).
        segmentation: (nz, ny, nx) uint8 labelmap on ``volume.grid`` (1 = prostate), or None.
        poses: (T, 4, 4) estimated frame_to_world, mm.
        motion: (T-1, 6) estimated inter-frame motion [mm, deg].
        report: JSON-serialisable summary (what ``report.json`` holds).
        out_dir: where the outputs were written, or None.
    """

    volume: Any
    segmentation: np.ndarray | None
    poses: np.ndarray
    motion: np.ndarray
    report: dict
    out_dir: Path | None = None
    files: dict = field(default_factory=dict)


def sweep_length_mm(poses: np.ndarray, point_image_mm: np.ndarray) -> float:
    """Path length (mm) of one image point (x, y, 0) carried by (T, 4, 4) poses."""
    p = poses[:, :3, :3] @ np.asarray(point_image_mm, float) + poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def describe_model(net) -> dict:
    """What the report says about the motion model (file, preset, N, S, training data)."""
    from .checkpoint import BUNDLED

    cfg = net.config
    prov = net.provenance or {}
    return {
        "path": str(net.path) if net.path else None,
        "bundled": net.path is not None and Path(net.path).resolve() == BUNDLED.resolve(),
        "preset": getattr(cfg, "preset", None),
        "method": cfg.model.method,
        "n_frames": cfg.model.n_frames,
        "size": cfg.model.size,
        "trained_on": prov.get("data"),
        "trained": prov.get("date"),
    }


def _frame_centre_mm(sweep: Sweep) -> np.ndarray:
    h, w = sweep.shape
    sx, sy = sweep.spacing
    return np.array([(w - 1) / 2 * sx, (h - 1) / 2 * sy, 0.0])


def _as_sweep(sweep_or_path, masks) -> Sweep:
    if isinstance(sweep_or_path, Sweep):
        if masks is not None and not isinstance(masks, (str, Path)):
            return sweep_or_path.with_(masks=np.asarray(masks))
        if isinstance(masks, (str, Path)):
            from .io import read_sweep

            m = read_sweep(masks, masks=None)
            return sweep_or_path.with_(masks=m.frames)
        return sweep_or_path
    from .io import read_sweep

    return read_sweep(sweep_or_path, masks="auto" if masks is None else masks)


def _evaluate(sweep, poses, per_frame, seg_source, spacing, report):
    """The paper's metrics against the sweep's own tracking.

    Trajectory: the estimate re-anchored at the first tracked pose. Segmentation (when the
    sweep has masks): the per-frame masks used (given or predicted) posed with the estimate,
    against the given masks posed with the tracking, both on one grid that holds both.
    """
    from . import metrics
    from .compounding import compound_masks, grid_for_sweep

    truth = sweep.poses
    aligned = metrics.align_first(poses, truth)
    out = metrics.trajectory_metrics(truth, aligned, spacing=sweep.spacing, frame_shape=sweep.shape)
    out["motion_correlation"] = [float(c) for c in metrics.motion_correlation(
        geometry.poses_to_params(truth), geometry.poses_to_params(aligned))]
    if per_frame is not None and sweep.masks is not None:
        from .errors import ResourceError

        # A prostate Dice needs no sub-millimetre voxels: at least 0.5 mm keeps the grid that
        # holds both trajectories small (0.5 mm is ~2 % of a 25 cc gland's diameter).
        sp = max(EVAL_VOXEL_MM, float(spacing) if spacing else float(np.mean(sweep.spacing)))
        grid = _union_grid(grid_for_sweep(sweep, truth, spacing=sp), grid_for_sweep(sweep, aligned, spacing=sp))
        try:
            ref = compound_masks(sweep.masks, truth, grid, sweep.spacing, field=sweep.field)
            est = compound_masks(per_frame, aligned, grid, sweep.spacing, field=sweep.field,
                                 largest_component=seg_source == "predicted")
        except ResourceError as e:  # an estimate far off the truth: the common grid would not fit
            out["segmentation_skipped"] = f"the grid holding both trajectories is too large: {e}"
        else:
            out.update(metrics.segmentation_metrics(ref, est, float(np.prod(grid.spacing))))
            out["segmentation_reference"] = "given masks posed with the tracked trajectory"
            out["segmentation_evaluated"] = f"{seg_source} masks posed with the estimated trajectory"
            out["segmentation_grid_mm"] = sp
    report["metrics_vs_tracking"] = {k: (float(v) if isinstance(v, (np.floating, float, int)) else v) for k, v in out.items()}


def _union_grid(a, b):
    """A grid with ``a``'s axes and spacing that holds both grids' boxes."""
    from .compounding import Grid

    d = np.asarray(a.direction, float)

    def corners(g):
        n = np.asarray(g.size, float) - 1
        ijk = np.array([[i, j, k] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])])
        return (np.asarray(g.origin) + (np.asarray(g.direction) @ (ijk * np.asarray(g.spacing)).T).T) @ d

    pts = np.vstack([corners(a), corners(b)])
    lo, hi = pts.min(0), pts.max(0)
    size = np.ceil((hi - lo) / np.asarray(a.spacing) - 1e-9).astype(int) + 1
    return Grid(origin=d @ lo, spacing=a.spacing, direction=d, size=tuple(int(x) for x in size))


def reconstruct(
    sweep_or_path,
    *,
    model=None,
    masks=None,
    out_dir=None,
    anchor: str = "frame0",
    spacing: float | None = None,
    stride: int = 1,
    batch_size: int = 16,
    device: str | None = "cpu",
    segmentation: str = "auto",
    segmentation_model=None,
    fmt: str = "nii.gz",
    interpolation: str | None = None,
    compounding: str | None = None,
    overwrite: bool = False,
    evaluate: bool = True,
    progress: Progress | None = None,
) -> Reconstruction:
    """Reconstruct an untracked (or tracked, ignoring its tracking) sweep with DC2-Net.

    Args:
        sweep_or_path: a :class:`Sweep` or a path any reader of :func:`dc2core.read_sweep` takes.
        model: a checkpoint path, a loaded motion model, or None for the bundled model.
        masks: per-frame prostate masks: a path, a (T, H, W) array, or None (masks found beside
            the input are used; otherwise the bundled segmentation network predicts them).
        out_dir: write the outputs there (staged, renamed when complete); None = in memory only.
        anchor: 'frame0' (world = frame 0's image frame) or 'first-pose' (world = the input's
            tracking frame, anchored at its first tracked pose).
        spacing: isotropic output voxel size in mm (default derived from the pixel spacing).
        stride: window stride of the sliding-window inference (1 = every window).
        segmentation: 'auto' (given masks, else predicted), 'given', 'predict' or 'none'.
        fmt: image format of the written volume and segmentation.
        evaluate: when the input carries tracking, put the paper's metrics in the report.

    Returns:
        :class:`Reconstruction`.
    """
    if anchor not in ANCHORS:
        raise DC2Error(f"anchor must be one of {ANCHORS}, got {anchor!r}")
    if fmt not in FORMATS:
        raise DC2Error(f"format must be one of {FORMATS}, got {fmt!r}")
    if stride < 1:
        raise DC2Error(f"stride must be >= 1, got {stride}")
    if out_dir is not None:
        from .io.outputs import check_new_path

        check_new_path(out_dir, overwrite=overwrite)  # refuse before any work
    progress = progress or Progress("none")
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    progress.stage("read")
    t0 = time.perf_counter()
    sweep = _as_sweep(sweep_or_path, masks)
    sweep.require_frames(2, why="sensorless reconstruction")
    timings["read"] = time.perf_counter() - t0

    from .checkpoint import load_motion_model
    from .inference import estimate_motion

    t0 = time.perf_counter()
    net = model if hasattr(model, "config") and hasattr(model, "net") else load_motion_model(model, device=device)
    timings["load_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # The tracking (if any) is withheld from the estimate: it is only used to evaluate.
    est = estimate_motion(net, sweep.with_(poses=None), stride=stride, batch_size=batch_size, progress=progress)
    timings["infer"] = time.perf_counter() - t0
    for w in est.warnings:
        progress.message(f"warning: {w}")

    if anchor == "first-pose":
        first = sweep.require_poses(why="--anchor first-pose")[0]
    else:
        first = np.eye(4)
    poses = geometry.integrate(est.motions, anchor=first)

    from .compounding import CompoundConfig, compound, grid_for_sweep

    progress.stage("compound")
    t0 = time.perf_counter()
    # One set of defaults: CompoundConfig's, the same as `dc2 compound`.
    cfg = CompoundConfig(**{k: v for k, v in (("interpolation", interpolation), ("compounding", compounding)) if v})
    grid = grid_for_sweep(sweep, poses, spacing=spacing)
    volume = compound(sweep, poses, config=cfg, grid=grid)
    timings["compound"] = time.perf_counter() - t0

    from .segmentation.volume import segment_on_grid

    vs = segment_on_grid(sweep, poses, volume.grid, mode=segmentation, model=segmentation_model, device=device,
                         progress=progress)
    seg, seg_source, per_frame = vs.labelmap, vs.source, vs.per_frame
    if seg is not None:
        timings["segmentation"] = vs.seconds
    if vs.note:
        progress.message(vs.note)
    voxel_cc = float(np.prod(volume.grid.spacing)) / 1000.0
    report: dict[str, Any] = {
        "input": str(sweep.meta.get("source", sweep.name)),
        "frames": sweep.n_frames,
        "pixel_spacing_mm": list(sweep.spacing),
        "frame_shape": list(sweep.shape),
        "anchor": anchor,
        "sweep_length_mm": sweep_length_mm(poses, _frame_centre_mm(sweep)),
        "volume": {
            "size": [int(s) for s in volume.grid.size],
            "spacing_mm": [float(s) for s in volume.grid.spacing],
            "origin_mm": [float(s) for s in volume.grid.origin],
            "direction": np.asarray(volume.grid.direction).round(9).tolist(),
            "coverage_fraction": float((volume.coverage > 0).mean()),
        },
        "segmentation": None if seg is None else {
            "source": seg_source,
            "prostate_volume_cc": float(seg.sum() * voxel_cc),
        },
        "prostate_volume_cc": None if seg is None else float(seg.sum() * voxel_cc),
        "model": (model_info := describe_model(net)),
        "stride": stride,
        "warnings": list(est.warnings) + ([vs.note] if vs.note else []),
        "note": "Motion estimated from the images alone (the input's tracking, if any, is used only for "
                "the metrics)." + (" The bundled model was trained on simulated transrectal sweeps only "
                                   "(see dc2core/weights/README.md)." if model_info["bundled"] else ""),
    }
    if evaluate and sweep.poses is not None:
        t0 = time.perf_counter()
        _evaluate(sweep, poses, per_frame, seg_source, spacing, report)
        timings["evaluate"] = time.perf_counter() - t0
    timings["total_before_write"] = time.perf_counter() - t_all
    report["timings_s"] = timings

    rec = Reconstruction(volume=volume, segmentation=seg, poses=poses, motion=est.params, report=report)
    if out_dir is not None:
        progress.stage("write")
        rec.files = write_outputs(rec, sweep, out_dir, fmt=fmt, overwrite=overwrite)
        rec.out_dir = Path(out_dir)
    progress.close()
    return rec


def write_trajectory_csv(poses: np.ndarray, path: Path) -> None:
    """One row per frame: index, then the 16 numbers of frame_to_world row by row (mm)."""
    header = "frame," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4))
    rows = np.column_stack([np.arange(len(poses)), poses.reshape(len(poses), 16)])
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt=["%d"] + ["%.9g"] * 16)


def write_outputs(rec: Reconstruction, sweep: Sweep, out_dir, *, fmt: str = "nii.gz", overwrite: bool = False) -> dict:
    """Write every output into ``out_dir`` atomically (staged folder, then renamed)."""
    from .io import write_plus_metafile
    from .io.itk import write_image
    from .io.outputs import OutputDir

    files = {}
    t0 = time.perf_counter()
    with OutputDir(out_dir, overwrite=overwrite) as stage:
        write_image(rec.volume.image, rec.volume.grid, stage / f"volume.{fmt}")
        files["volume"] = f"volume.{fmt}"
        if rec.segmentation is not None:
            write_image(rec.segmentation.astype(np.uint8), rec.volume.grid, stage / f"segmentation.{fmt}")
            files["segmentation"] = f"segmentation.{fmt}"
        write_trajectory_csv(rec.poses, stage / "trajectory.csv")
        files["trajectory_csv"] = "trajectory.csv"
        write_plus_metafile(sweep.with_(poses=rec.poses, masks=None), stage / "trajectory.igs.mha")
        files["trajectory_metafile"] = "trajectory.igs.mha"
        rec.report["files"] = files
        rec.report["timings_s"]["write"] = time.perf_counter() - t0  # everything but report.json itself
        (stage / "report.json").write_text(json.dumps(rec.report, indent=2))
    return files
