"""TUS-REC challenge scans (``.h5``): ``frames`` (N, H, W) uint8, ``tforms`` (N, 4, 4) tool-to-camera mm.

The scan carries no calibration; TUS-REC ships it as ``calib_matrix.csv``: two 4x4 matrices,
first the image pixel -> image mm scale, then image mm -> tool (read by
:func:`dc2core.io.calibration.read_calibration`). TUS-REC's pixel coordinates start at 1 (its
baseline's ``reference_image_points``: x = column + 1, y = row + 1; its landmarks likewise), so
DC2's pixel (col, row), 0-based, is TUS-REC's (col + 1, row + 1). Poses here::

    pixel_to_tool = image_mm_to_tool @ pixel_to_mm @ translate(1, 1, 0)
    frame_to_world_i = tforms[i] @ pixel_to_tool @ diag(1/sx, 1/sy, 1, 1)

i.e. ``tforms[i] @ image_mm_to_tool @ translate(sx, sy, 0)`` (for a diagonal scale) with DC2's
image frame in mm; world = the camera frame. Every pixel lands where the challenge puts it.

The training data holds both datasets in one file; the test / validation layout splits a scan into
``frames/SUB/SCAN.h5`` ('frames' only) and ``transfs/SUB/SCAN.h5`` ('tforms' only). Given the frames
file, the transforms are read from that companion when it exists; a frames-only scan without one is
read untracked (``poses = None``, ``meta["note"]`` says so), as a file without transforms is elsewhere.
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
        (``image_affine`` when the calibration is not rigid); for a frames-only file, the poses of
        its ``transfs/`` companion (:func:`companion_tforms`, ``meta["transforms"]``), or None.
    """
    import h5py

    p = Path(path)
    if calibration is None:
        raise SweepError("TUS-REC scans need calibration= (the calib_matrix.csv path, or a dict with "
                         "'spacing' and 'image_to_tool')", path=p)
    cal = as_calibration(calibration, path=p, to_frame="Tool")
    sp, image_to_tool = cal.spacing, cal.rigid
    with _open(p) as f:
        if "frames" not in f or not isinstance(f["frames"], h5py.Dataset):
            raise FileFormatError(f"no dataset 'frames' (TUS-REC scans hold 'frames' and 'tforms'); "
                                  f"found {sorted(f.keys())}", path=p)
        fr = f["frames"]
        if fr.ndim != 3 or fr.shape[0] < 1:
            raise FileFormatError(f"'frames' must be (N, H, W) with N >= 1, got {fr.shape}", path=p)
        if fr.dtype.kind not in "uif":
            raise FileFormatError(f"'frames' holds {fr.dtype} values, expected image intensities (uint8)", path=p)
        need = int(np.prod(fr.shape, dtype=object)) * fr.dtype.itemsize
        stored = fr.id.get_storage_size()
        if need > MAX_RATIO * stored + (1 << 20):
            raise FileFormatError(f"'frames' {fr.shape} {fr.dtype} needs {need} bytes but only {stored} are "
                                  "stored (truncated or hostile)", path=p)
        n = fr.shape[0]
        tf_path = p
        if "tforms" in f:
            tforms = _read_tforms(f, n, p)
        else:
            tf_path = companion_tforms(p)
            tforms = None
            if tf_path is not None:
                with _open(tf_path) as g:
                    if "tforms" not in g:
                        raise FileFormatError(f"no dataset 'tforms' (the transforms of {p.name}); found "
                                              f"{sorted(g.keys())}", path=tf_path)
                    tforms = _read_tforms(g, n, tf_path)
        try:
            frames = np.asarray(fr[()])
        except (OSError, ValueError, TypeError) as e:
            raise FileFormatError(f"cannot read the datasets ({e})", path=p) from e
    meta = {"source": str(p), "format": "tusrec-h5", "world": "camera", "calibration": cal.summary(frames.shape[1:]),
            "spacing_source": "calibration"}
    poses = None
    if tforms is None:
        meta["world"] = None
        meta["note"] = ("no 'tforms' in the file and no transfs/ companion (the TUS-REC test layout "
                        "frames/SUB/SCAN.h5 + transfs/SUB/SCAN.h5): read untracked")
    else:
        labels = [f"tforms[{k}]" for k in range(len(tforms))]
        check_matrices(tforms, labels, path=tf_path, rigid=True)
        poses = tforms @ image_to_tool
        meta["pose_source"] = f"tforms{'' if tf_path == p else ' of ' + tf_path.name} @ calibration"
        if tf_path != p:
            meta["transforms"] = str(tf_path)
    if frames.dtype != np.uint8:
        frames = frames.astype(np.float32)
    return Sweep(frames=frames, spacing=sp, poses=poses, name=case_name(p), image_affine=cal.sweep_image_affine,
                 meta=meta)


def _open(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise FileFormatError(f"cannot open as HDF5 ({e})", path=path) from e


def _read_tforms(f, n: int, path: Path) -> np.ndarray:
    import h5py

    tf = f["tforms"]
    if not isinstance(tf, h5py.Dataset) or tf.shape != (n, 4, 4):
        raise FileFormatError(f"'tforms' must be ({n}, 4, 4) for {n} frames, got "
                              f"{getattr(tf, 'shape', 'a group')}", path=path)
    try:
        return np.asarray(tf[()], dtype=np.float64)
    except (OSError, ValueError, TypeError) as e:
        raise FileFormatError(f"cannot read 'tforms' ({e})", path=path) from e


def companion_tforms(path: str | Path) -> Path | None:
    """``ROOT/transfs/SUB/SCAN.h5`` for ``ROOT/frames/SUB/SCAN.h5`` (TUS-REC's test and validation
    layout keeps the frames and the transforms of a scan in two files), when it exists."""
    p = Path(path)
    if p.parent.parent.name.lower() != "frames":
        return None
    cand = p.parent.parent.parent / "transfs" / p.parent.name / p.name
    return cand if cand.is_file() and cand.resolve() != p.resolve() else None
