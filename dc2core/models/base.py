"""The contract every motion network in DC2 follows.

``forward(x)`` takes ``x: (B, 1, N, S, S)`` float32 (N consecutive preprocessed
frames along depth) and returns :class:`MotionOutput`:

- ``motion``: (B, 6) predicted mean inter-frame motion of the segment (paper eq. 1),
  in *normalised* units: divide by nothing, multiply by the checkpoint's
  ``label_scale`` (mm, mm, mm, deg, deg, deg) to get physical units.
- ``features``: (B, F) the pooled feature vector (for the margin ranking loss).
"""
from __future__ import annotations

from typing import NamedTuple

import torch


class MotionOutput(NamedTuple):
    motion: torch.Tensor
    features: torch.Tensor
