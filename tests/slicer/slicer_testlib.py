"""Shared helpers of the SlicerDC2 tests (a uniquely named module: two test
folders with a ``conftest`` each cannot both be imported by name).

Tests of SlicerDC2's non-Slicer logic (SlicerDC2/SlicerDC2Lib) against the real dc2.

3D Slicer cannot run here; what its module does outside Slicer calls is tested
with plain pytest, and the MRML side with Kitware's slicer-core wheel when
DC2_SLICER_PY names a Python that has it (test_slicer_mrml.py).
"""
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
MODULE_DIR = REPO / "SlicerDC2"
for _path in (MODULE_DIR, REPO / "tests"):  # SlicerDC2Lib; tests/igtl_testlib.py
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))


def tracked_sweep(n_frames: int = 12, h: int = 40, w: int = 48, step_mm: float = 0.8):
    """A small tracked sweep with masks: a bright disc (the 'prostate') moving through
    parallel frames 0.8 mm apart along the elevational axis."""
    from dc2core.sweep import Sweep

    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.zeros((n_frames, h, w), np.uint8)
    masks = np.zeros((n_frames, h, w), np.uint8)
    for t in range(n_frames):
        r = 10.0 * np.sqrt(max(0.0, 1.0 - ((t - n_frames / 2) / (n_frames / 2 + 1)) ** 2))
        disc = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 <= r ** 2
        frames[t] = 40 + 10 * ((xx + yy + t) % 3)
        frames[t][disc] = 200
        masks[t][disc] = 1
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, 2, 3] = step_mm * np.arange(n_frames)
    return Sweep(frames=frames, spacing=(0.5, 0.5), poses=poses, masks=masks, name="tracked")


