"""Readers and writers of sweeps, one module per format.

Public API::

    read_sweep(path, *, masks="auto", spacing=None, image_to_probe=None, calibration=None,
               poses_csv=None, transforms=None) -> Sweep
    write_plus_metafile(sweep, path, *, overwrite=False, compress=True, write_masks=False) -> Path
    read_poses_csv(path, n_frames) -> (T, 4, 4)
    read_calibration(path, *, from_frame="Image", to_frame="Probe") -> Calibration

Formats and conventions: docs/file-formats.md. Heavy libraries (cv2, h5py, pynrrd) are
imported only by the reader that needs them.
"""
from __future__ import annotations

from .plus_writer import write_plus_metafile
from .read import read_sweep
from .calibration import Calibration, read_calibration
from .video import read_poses_csv

__all__ = ["read_sweep", "write_plus_metafile", "read_poses_csv", "read_calibration", "Calibration"]
