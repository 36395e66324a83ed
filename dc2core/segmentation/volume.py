"""The 3D prostate segmentation of a reconstruction, on the volume's own grid.

One function for every front end (`dc2 reconstruct`, `dc2 compound`, batch, Slicer):

- masks given with the sweep (or found beside it): posed with the trajectory and compounded;
- otherwise the bundled (or given) 2D network predicts per-frame probabilities, which are
  posed, compounded, thresholded at 0.5, the largest connected component kept, holes filled.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from ..errors import DC2Error, SweepError
from ..options import SEGMENTATION_MODES


class VolumeSegmentation(NamedTuple):
    """labelmap: (nz, ny, nx) uint8 on the grid (1 = prostate) or None; source: 'given' |
    'predicted' | None; per_frame: the (T, H, W) masks or probabilities that were posed."""

    labelmap: np.ndarray | None
    source: str | None
    per_frame: np.ndarray | None
    seconds: float
    note: str | None = None


def segment_on_grid(sweep, poses, grid, *, mode: str = "auto", model=None, device="cpu", progress=None,
                    max_memory_gb: float | None = None) -> VolumeSegmentation:
    """Segment the prostate of ``sweep`` posed by ``poses`` (T, 4, 4) on ``grid``.

    Args:
        mode: 'auto' (given masks, else predicted), 'given', 'predict' or 'none'.
        model: segmentation checkpoint path (None = the bundled model).
    """
    from ..compounding import compound_masks

    if mode not in SEGMENTATION_MODES:
        raise DC2Error(f"segmentation mode must be one of {SEGMENTATION_MODES}, got {mode!r}")
    kw = {"image_affine": sweep.image_affine}  # a non-rigid calibration places the masks as it places the pixels
    if max_memory_gb is not None:
        kw["max_memory_gb"] = max_memory_gb
    t0 = time.perf_counter()
    if mode == "none":
        return VolumeSegmentation(None, None, None, 0.0)
    if sweep.masks is not None and mode in ("auto", "given"):
        lab = compound_masks(sweep.masks, poses, grid, sweep.spacing, field=sweep.field, **kw)
        return VolumeSegmentation(lab, "given", sweep.masks, time.perf_counter() - t0)
    if mode == "given":
        raise SweepError("given masks were asked for, but the sweep has none", path=sweep.meta.get("source"))
    from .model import load_segmentation_model
    from .predict import predict_probabilities

    try:
        net = load_segmentation_model(model, device=device)
    except DC2Error as e:
        if mode == "auto" and model is None:
            return VolumeSegmentation(None, None, None, 0.0, note=f"no segmentation: {e}")
        raise
    if progress is not None:
        progress.stage("segment", sweep.n_frames)
    probs = predict_probabilities(net, sweep, progress=progress)
    lab = compound_masks(probs, poses, grid, sweep.spacing, field=sweep.field, largest_component=True, **kw)
    return VolumeSegmentation(lab, "predicted", probs, time.perf_counter() - t0)
