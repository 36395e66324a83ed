"""Dice of per-frame segmentations: per frame and pooled by patient."""
from __future__ import annotations

import numpy as np


def frame_dice(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(T, H, W) binary stacks -> (T,) Dice per frame; NaN where both are empty."""
    p = np.asarray(pred).astype(bool).reshape(pred.shape[0], -1)
    g = np.asarray(true).astype(bool).reshape(true.shape[0], -1)
    inter = (p & g).sum(axis=1).astype(np.float64)
    total = p.sum(axis=1) + g.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, 2 * inter / np.maximum(total, 1), np.nan)


def dice_counts(pred: np.ndarray, true: np.ndarray) -> tuple[int, int]:
    """(intersection, |pred| + |true|) of two binary stacks, for pooling over frames."""
    p = np.asarray(pred).astype(bool)
    g = np.asarray(true).astype(bool)
    return int((p & g).sum()), int(p.sum() + g.sum())


def summarise(per_patient: dict[str, dict[str, list]]) -> dict[str, float]:
    """Per-patient lists of frame Dice values and pooled counts -> summary numbers.

    ``per_patient[p] = {"frame": [dice of frames whose truth is non-empty], "inter": [..], "total": [..]}``.
    Returns mean over patients of (pooled stack Dice, mean frame Dice), plus the frame mean
    over all frames.
    """
    pooled, frame_means, all_frames = [], [], []
    for rec in per_patient.values():
        tot = sum(rec["total"])
        pooled.append(2 * sum(rec["inter"]) / tot if tot else 1.0)
        if rec["frame"]:
            frame_means.append(float(np.mean(rec["frame"])))
            all_frames.extend(rec["frame"])
    return {
        "patient_dice": float(np.mean(pooled)) if pooled else float("nan"),
        "patient_frame_dice": float(np.mean(frame_means)) if frame_means else float("nan"),
        "frame_dice": float(np.mean(all_frames)) if all_frames else float("nan"),
        "n_patients": len(per_patient),
        "n_frames": len(all_frames),
    }
