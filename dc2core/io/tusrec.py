"""TUS-REC challenge scans (``.h5``): ``frames`` (N, H, W) uint8, ``tforms`` (N, 4, 4) tool-to-camera mm.

The scan carries no calibration; TUS-REC ships it as ``calib_matrix.csv``: two 4x4 matrices,
first the image pixel -> image mm scale, then image mm -> tool (read by
:func:`dc2core.io.calibration.read_calibration`). Poses here::

    pixel_to_tool = image_mm_to_tool @ pixel_to_mm
    frame_to_world_i = tforms[i] @ pixel_to_tool @ diag(1/sx, 1/sy, 1, 1)

i.e. ``tforms[i] @ image_to_tool`` with the image frame in mm; world = the camera frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from ._common import case_name, check_matrices
from .calibration import as_calibration


#: Largest expansion of stored HDF5 bytes we believe (gzip cannot exceed about 1032:1).
MAX_RATIO = 1100


def read_tusrec_sweep(path: str | Path, *, calibration=None) -> Sweep:
    """Read a TUS-REC ``.h5`` scan; ``calibration`` is required: the ``calib_matrix.csv`` path (or
    any file :func:`dc2core.io.calibration.read_calibration` reads), a
    :class:`~dc2core.io.calibration.Calibration`, or a dict ``{"spacing": (sx, sy), "image_to_tool": 4x4}``.

    Returns:
        Sweep: frames (N, H, W) uint8, poses (N, 4, 4) frame_to_world in the camera frame, mm
        (``image_affine`` when the calibration is not rigid).
    """
    import h5py

    p = Path(path)
    if calibration is None:
        raise SweepError("TUS-REC scans need calibration= (the calib_matrix.csv path, or a dict with "
                         "'spacing' and 'image_to_tool')", path=p)
    cal = as_calibration(calibration, path=p, to_frame="Tool")
    sp, image_to_tool = cal.spacing, cal.rigid
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise FileFormatError(f"cannot open as HDF5 ({e})", path=p) from e
    with f:
        for key in ("frames", "tforms"):
            if key not in f or not isinstance(f[key], h5py.Dataset):
                raise FileFormatError(f"no dataset {key!r} (TUS-REC scans hold 'frames' and 'tforms'); "
                                      f"found {sorted(f.keys())}", path=p)
        fr, tf = f["frames"], f["tforms"]
        if fr.ndim != 3 or fr.shape[0] < 1:
            raise FileFormatError(f"'frames' must be (N, H, W) with N >= 1, got {fr.shape}", path=p)
        if tf.shape != (fr.shape[0], 4, 4):
            raise FileFormatError(f"'tforms' must be ({fr.shape[0]}, 4, 4) for {fr.shape[0]} frames, got {tf.shape}",
                                  path=p)
        need = int(np.prod(fr.shape, dtype=object)) * fr.dtype.itemsize
        stored = fr.id.get_storage_size()
        if need > MAX_RATIO * stored + (1 << 20):
            raise FileFormatError(f"'frames' {fr.shape} {fr.dtype} needs {need} bytes but only {stored} are "
                                  "stored (truncated or hostile)", path=p)
        try:
            frames = np.asarray(fr[()])
            tforms = np.asarray(tf[()], dtype=np.float64)
        except (OSError, ValueError, TypeError) as e:
            raise FileFormatError(f"cannot read the datasets ({e})", path=p) from e
    labels = [f"tforms[{k}]" for k in range(len(tforms))]
    check_matrices(tforms, labels, path=p, rigid=True)
    poses = tforms @ image_to_tool
    if frames.dtype != np.uint8:
        frames = frames.astype(np.float32)
    return Sweep(frames=frames, spacing=sp, poses=poses, name=case_name(p), image_affine=cal.sweep_image_affine,
                 meta={"source": str(p), "format": "tusrec-h5", "world": "camera",
                       "calibration": cal.summary(frames.shape[1:])})
