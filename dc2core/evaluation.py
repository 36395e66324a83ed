"""The one evaluation of a motion estimate against a sweep's tracking.

``dc2 reconstruct``'s report, ``dc2 evaluate``, the benchmarks and the Slicer module all call
:func:`evaluate_sweep`, so a sweep and a motion give the same figures wherever they are
measured (docs/evaluation.md). The metrics themselves are pure functions in
:mod:`dc2core.metrics`; this module fixes *where* they are measured:

- **Corner points**: the four corner pixels of the full frame (and every pixel for TUS-REC's
  GPE/LPE). The metric then depends on the frame and the poses only, never on a fan detector's
  heuristic or on whether a reader happened to carry a field, so two tools (and two DC2
  versions) measure the same sweep the same way; it is also the pixel set TUS-REC scores.
- **Anchor**: the estimate is re-anchored at the first tracked pose (:func:`metrics.align_first`).
- **Frames**: every frame of the sweep, or, where a recording's tracking is invalid in some frames
  (their images are kept for the estimate, :func:`dc2core.io.read_all_images`), the frames whose
  tracking is valid: the estimated trajectory subsampled there (``index=``, :func:`motion_at`).
- **Segmentation grid**: one grid holding the masks posed by both trajectories (only the
  pixels where either mask set is ever set, so the grid is the prostate's box, not the sweep's),
  aligned with the mean frame orientation, at ``voxel_mm`` (default: the mean pixel spacing),
  coarsened only if that grid would exceed :data:`MAX_EVAL_VOXELS`.
"""
from __future__ import annotations

import numpy as np

from .errors import DC2Error

__all__ = ["DOF", "MAX_EVAL_VOXELS", "evaluate_sweep", "mask_metrics", "common_grid", "tracked_index", "motion_at"]

DOF = ("tx", "ty", "tz", "ax", "ay", "az")
#: Largest segmentation-comparison grid (voxels) before its spacing is coarsened (64 Mi, 64 MiB as uint8).
MAX_EVAL_VOXELS = 1 << 26


def tracked_index(sweep, truth) -> np.ndarray:
    """The positions in ``sweep`` of the frames of ``truth``: every frame when ``truth`` is
    ``sweep``, else ``sweep.meta["tracked_frames"]`` (:func:`dc2core.io.read_all_images`)."""
    if truth is sweep:
        return np.arange(sweep.n_frames)
    idx = np.asarray(sweep.meta.get("tracked_frames", []), dtype=np.int64)
    if idx.shape != (truth.n_frames,) or (idx.size and (idx[0] < 0 or idx[-1] >= sweep.n_frames
                                                         or (np.diff(idx) <= 0).any())):
        raise DC2Error(f"the tracked frames ({truth.n_frames}) are not the sweep's meta['tracked_frames'] "
                       f"({idx.size} of {sweep.n_frames} frames)")
    return idx


def motion_at(params, index) -> np.ndarray:
    """(len(index)-1, 6) the motion between the frames ``index`` (increasing) of the trajectory that
    the (T-1, 6) ``params`` [mm, deg] integrate to: the estimated trajectory subsampled there (a
    gap across frames left out is the motion composed over them)."""
    from .geometry import integrate, poses_to_params

    return poses_to_params(integrate(np.asarray(params, dtype=np.float64))[np.asarray(index)])


def _frames_at(masks, index):
    """Per-frame masks (an array, or :class:`~dc2core.segmentation.predict.FrameProbabilities`) at ``index``."""
    import dataclasses

    if masks is None:
        return None
    if hasattr(masks, "small"):
        return dataclasses.replace(masks, small=masks.small[index])
    return np.asarray(masks)[index]


def common_grid(sweep, trajectories, *, spacing_mm: float, field=None):
    """One grid, oriented on the mean orientation of every trajectory's frames, that holds the
    ``field`` pixels (default every pixel) of ``sweep`` posed by each (T, 4, 4) trajectory."""
    from .compounding.grid import grid_for_sweep
    from .sweep import Sweep

    trajectories = [np.asarray(p, dtype=np.float64) for p in trajectories]
    fld = np.ones(sweep.shape, bool) if field is None else np.asarray(field, bool)
    # A stand-in sweep of len(trajectories) x T frames: only its shape and spacing are used.
    stand_in = Sweep(np.broadcast_to(np.zeros((1, 1, 1), np.uint8), (len(trajectories) * sweep.n_frames, *sweep.shape)),
                     sweep.spacing, name=sweep.name)
    return grid_for_sweep(stand_in, np.concatenate(trajectories), spacing=spacing_mm, field=fld)


def _comparison_grid(sweep, true, pred, region, voxel_mm):
    sp = float(voxel_mm) if voxel_mm else float(np.mean(sweep.spacing))
    grid = common_grid(sweep, [true, pred], spacing_mm=sp, field=region)
    if grid.n_voxels > MAX_EVAL_VOXELS:
        sp *= (grid.n_voxels / MAX_EVAL_VOXELS) ** (1 / 3) * 1.001
        grid = common_grid(sweep, [true, pred], spacing_mm=sp, field=region)
    return grid


def mask_metrics(sweep, true, pred, *, masks_pred=None, voxel_mm=None, largest_component: bool = False) -> dict:
    """Dice and volumes: the sweep's masks posed with ``true`` against ``masks_pred`` (default the
    same masks) posed with ``pred``, on one grid (see the module docstring)."""
    from .compounding import compound_masks
    from .metrics import segmentation_metrics

    masks_true = sweep.masks
    masks_pred = masks_true if masks_pred is None else masks_pred
    binary_pred = (np.asarray(masks_pred) > 0.5) if masks_pred.dtype != np.uint8 else masks_pred > 0
    grid = _comparison_grid(sweep, true, pred, (masks_true > 0).any(axis=0) | binary_pred.any(axis=0), voxel_mm)
    lab_true = compound_masks(masks_true, true, grid, sweep.spacing, field=sweep.field, image_affine=sweep.image_affine)
    lab_pred = compound_masks(masks_pred, pred, grid, sweep.spacing, field=sweep.field, image_affine=sweep.image_affine,
                              largest_component=largest_component)
    out = segmentation_metrics(lab_true, lab_pred, float(np.prod(grid.spacing)))
    out["segmentation_grid_mm"] = float(grid.spacing[0])
    return out


def evaluate_sweep(sweep, pred_params, *, masks_pred=None, voxel_mm=None, pixel_step: int = 4,
                   largest_component: bool = False, index=None) -> dict:
    """Every metric of one tracked sweep given an estimated (T-1, 6) motion [mm, deg].

    Args:
        sweep: a tracked :class:`dc2core.sweep.Sweep` (its poses are the truth).
        pred_params: (T-1, 6) estimated inter-frame motion, mm and degrees; with ``index``, the
            (T_all-1, 6) motion of the sweep of every image that ``sweep`` is a subset of.
        masks_pred: per-frame masks posed with the estimate (default ``sweep.masks``: then the
            Dice measures the motion alone); e.g. the segmentation network's (with ``index``, one
            per image: those at ``index`` are used).
        index: the positions of ``sweep``'s frames among the images the motion was estimated on
            (:func:`tracked_index`): the metrics are those of the estimated trajectory subsampled
            there (:func:`motion_at`), and ``metrics_on`` says so.
        voxel_mm: voxel of the segmentation-comparison grid (default mean pixel spacing).
        pixel_step: pixel subsampling of the TUS-REC GPE/LPE.
        largest_component: keep only the largest component of the estimated labelmap (as the
            reconstruction does with predicted masks).

    Returns:
        dict of floats: the paper's trajectory metrics (docs/evaluation.md), TUS-REC ``gpe_mm``/
        ``lpe_mm``, ``corr_<dof>`` and ``corr_mean``, ``true_mean_<dof>``/``pred_mean_<dof>``,
        ``tilt_lever_true_mm``/``tilt_lever_pred_mm`` (:func:`~dc2core.metrics.tilt_lever_mm`), and
        with masks ``dice``, ``volume_*_cc``, ``segmentation_grid_mm``.
    """
    from .geometry import integrate, poses_to_params
    from .metrics import motion_correlation, pixel_errors, tilt_lever_mm, trajectory_metrics

    true = sweep.require_poses(why="evaluation")
    pred_params = np.asarray(pred_params, dtype=np.float64)
    subset = None
    if index is not None:
        index = np.asarray(index, dtype=np.int64)
        n_all = pred_params.shape[0] + 1
        if index.shape != (sweep.n_frames,) or index.min() < 0 or index.max() >= n_all or (np.diff(index) <= 0).any():
            raise DC2Error(f"index must give the increasing positions of the {sweep.n_frames} tracked frames among "
                           f"the {n_all} estimated ones")
        if index.size < n_all:  # (else index is every frame)
            subset = (f"the {index.size} of {n_all} frames whose tracking is valid: the estimated trajectory "
                      "(of every image) subsampled at them")
            pred_params = motion_at(pred_params, index)
            masks_pred = _frames_at(masks_pred, index)
    if pred_params.shape != (sweep.n_frames - 1, 6):
        raise DC2Error(f"the estimated motion has shape {pred_params.shape}, expected ({sweep.n_frames - 1}, 6) "
                       f"for {sweep.n_frames} frames")
    if pixel_step < 1:
        raise DC2Error(f"pixel_step must be >= 1, got {pixel_step}")
    if voxel_mm is not None and not voxel_mm > 0:
        raise DC2Error(f"voxel_mm must be a positive size in mm, got {voxel_mm}")
    pred = integrate(pred_params, anchor=true[0])
    true_params = poses_to_params(true)
    row = {"n_frames": sweep.n_frames}
    if subset is not None:
        row["metrics_on"] = subset
    row.update(trajectory_metrics(true, pred, spacing=sweep.spacing, frame_shape=sweep.shape))
    row.update(pixel_errors(true, pred, spacing=sweep.spacing, frame_shape=sweep.shape, step=pixel_step))
    corr = motion_correlation(true_params, pred_params)
    for k, d in enumerate(DOF):
        row[f"corr_{d}"] = float(corr[k])
    row["corr_mean"] = float(np.nanmean(corr)) if np.isfinite(corr).any() else float("nan")
    for k, d in enumerate(DOF):
        row[f"true_mean_{d}"] = float(true_params[:, k].mean())
        row[f"pred_mean_{d}"] = float(pred_params[:, k].mean())
    row["tilt_lever_true_mm"] = tilt_lever_mm(true_params)
    row["tilt_lever_pred_mm"] = tilt_lever_mm(pred_params)
    if sweep.masks is not None and sweep.masks.any():
        row.update(mask_metrics(sweep, true, pred, masks_pred=masks_pred, voxel_mm=voxel_mm,
                                largest_component=largest_component))
    return row
