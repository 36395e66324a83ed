"""Per-frame 2D prostate segmentation (MONAI UNet), bundled and used by ``reconstruct``.

Public API::

    load_segmentation_model(path_or_None, device="cpu") -> SegmentationModel   (None = bundled)
    predict_probabilities(model, sweep, *, batch_size=32, temporal_sigma=2.0, progress=None)
        -> (T, H, W) float32 in [0, 1], the frames' geometry, 0 outside sweep.field
    segment_sweep(model, sweep) -> (T, H, W) float32   (the pipeline's call)
    train_segmentation(data_dir, out_dir, *, config=SegConfig(), train=SegTrainConfig(), init=None) -> SegTrainResult
    area_jitter(masks) -> float      mean |A_t - A_(t-1)| / mean A
    SegConfig, SegTrainConfig, SegmentationModel, new_segmentation_model, save_segmentation_model

The 3D labelmap is ``dc2core.compounding.compound_masks(probs, poses, grid, spacing, ...)``.
"""
from __future__ import annotations

from .model import (SegConfig, SegmentationModel, load_segmentation_model, new_segmentation_model,
                    save_segmentation_model)
from .predict import DEFAULT_TEMPORAL_SIGMA, area_jitter, predict_probabilities, segment_sweep, smooth_along_sweep

__all__ = [
    "DEFAULT_TEMPORAL_SIGMA", "SegConfig", "SegTrainConfig", "SegTrainResult", "SegmentationModel", "area_jitter",
    "load_segmentation_model", "new_segmentation_model", "predict_probabilities", "save_segmentation_model",
    "segment_sweep", "smooth_along_sweep", "train_segmentation",
]


def __getattr__(name):
    # training pulls in monai.losses and the readers: only when asked for
    if name in ("SegTrainConfig", "SegTrainResult", "train_segmentation"):
        from . import train

        return getattr(train, name)
    raise AttributeError(f"module 'dc2core.segmentation' has no attribute {name!r}")
