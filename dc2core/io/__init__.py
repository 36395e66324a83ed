"""Readers and writers of sweeps, one module per format.

Public API::

    read_sweep(path, *, masks="auto", spacing=None, image_to_probe=None, calibration=None,
               poses_csv=None, transforms=None, reference=None, tracking="require",
               invalid_tracking="drop") -> Sweep
    read_all_images(path, **read_sweep's) -> (Sweep, tracked Sweep | None)
                                                      (sensorless work: every image, and the
                                                      frames with valid tracking to score on)
    read_calibration(path, *, from_frame="Image", to_frame="Probe") -> Calibration
    read_device_set(path) -> DeviceSet                (a device set's CoordinateDefinitions, as they are)
    read_plus_settings(path) -> dict                  (a device set's VolumeReconstruction)
    plus_imaging_field(settings, shape) -> (H, W) bool (PLUS's clip rectangle and fan)
    require_metric_spacing(sweep) -> Sweep            (refuses a placeholder pixel spacing)
    write_plus_metafile(sweep, path, *, overwrite=False, compress=True, write_masks=False) -> Path
    write_plus_nrrd(sweep, path, *, overwrite=False, compress=True, write_masks=False) -> Path
    read_poses_csv(path, n_frames) -> (T, 4, 4)

Formats and conventions: docs/file-formats.md and docs/plus.md. Heavy libraries (cv2, h5py,
pynrrd, SimpleITK) are imported only by the reader that needs them.
"""
from __future__ import annotations

from .calibration import Calibration, DeviceSet, read_calibration, read_device_set
from .plus_settings import plus_imaging_field, read_plus_settings
from .plus_writer import write_plus_metafile, write_plus_nrrd
from .dropout import read_all_images
from .read import read_sweep, require_metric_spacing
from .video import read_poses_csv

__all__ = ["read_sweep", "read_all_images",
           "write_plus_metafile", "write_plus_nrrd", "read_poses_csv", "read_calibration",
           "read_device_set", "Calibration", "DeviceSet", "require_metric_spacing", "read_plus_settings",
           "plus_imaging_field"]
