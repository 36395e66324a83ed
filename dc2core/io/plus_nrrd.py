"""PLUS ``.igs.nrrd`` sequences, read into the same per-frame fields as a PLUS metafile.

PLUS (vtkIGSIONrrdSequenceIO) writes a NRRD0004 file whose header holds, besides the NRRD fields,
key/value pairs ``ultrasound image orientation:=MF``, ``ultrasound image type:=BRIGHTNESS`` and
one ``Seq_FrameNNNN_<Field>:=value`` per frame field (``..._<From>To<To>Transform``,
``...TransformStatus``, ``Timestamp``, and ``Status``: the image status, ``ImageStatus`` in a
metafile). Layouts read:

- 2-D space (what PLUS writes for 2-D frames): ``dimension: 3``, ``kinds: domain domain list``,
  ``sizes: W H T``, ``space dimension: 2``, ``space directions: (sx,0) (0,sy) none``;
- 3-D space: ``kinds: domain domain domain list``, ``sizes: W H 1 T``, 3-vectors;
- one frame: ``dimension: 2``, ``kinds: domain domain`` (no frame axis);
- colour: a leading ``vector`` axis (``sizes: C W H T``), made grey as in a metafile;
- ``encoding: raw`` or ``gz`` / ``gzip`` (and ``bzip2``, which PLUS itself cannot read), data
  attached or in a ``data file``.

The geometry is in the per-frame transforms (PLUS ignores ``space directions``, as it ignores a
metafile's ElementSpacing); their lengths are the file's own spacing, used only when nothing
better exists. Frames are flipped to MF as in a metafile, and :func:`~dc2core.io.plus.plus_sweep`
does the rest, so both formats behave alike.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from . import metafile
from ._common import to_gray
from .plus import orientation_flips, plus_sweep
from .slicer_seq import read_nrrd_array

#: NRRD key/value names of PLUS -> the metafile field names the shared code reads.
PLUS_KEYS = {"ultrasound image orientation": "UltrasoundImageOrientation",
             "ultrasound image type": "UltrasoundImageType"}
_VECTOR_KINDS = ("vector", "rgb-color", "rgba-color", "3-color", "4-color")


def _axes(header, dim: int, p: Path) -> tuple[list[int], list[int], list[int]]:
    """(list axis (0 or 1), domain axes (2 or 3), vector axis (0 or 1)) from ``kinds``."""
    kinds = [str(k).lower() for k in header.get("kinds", [])]
    if not kinds:
        kinds = ["domain"] * dim if dim == 2 else ["domain"] * (dim - 1) + ["list"]
    if len(kinds) != dim:
        raise FileFormatError(f"kinds {kinds} must have one entry per axis ({dim})", path=p)
    lst = [i for i, k in enumerate(kinds) if k in ("list", "time")]
    dom = [i for i, k in enumerate(kinds) if k in ("domain", "space")]
    vec = [i for i, k in enumerate(kinds) if k in _VECTOR_KINDS]
    if len(lst) > 1 or len(vec) > 1 or len(dom) not in (2, 3) or len(lst) + len(dom) + len(vec) != dim:
        raise FileFormatError(f"kinds {kinds}: expected 2 or 3 domain axes, at most one list (frame) axis and at "
                              "most one vector (colour) axis", path=p)
    return lst, dom, vec


def _spacing(header, dom: list[int], p: Path) -> tuple[float, float] | None:
    sd = header.get("space directions")
    if sd is None:
        return None
    sd = np.asarray(sd, dtype=np.float64)
    if sd.ndim != 2 or sd.shape[0] <= max(dom):
        raise FileFormatError(f"space directions must hold one vector (or none) per axis, got shape {sd.shape}",
                              path=p)
    dx, dy = sd[dom[0]], sd[dom[1]]
    norms = (float(np.linalg.norm(dx)), float(np.linalg.norm(dy)))
    if not (np.isfinite(norms).all() and min(norms) > 0):
        raise FileFormatError(f"space directions of the image axes are not finite nonzero vectors: {dx}, {dy}",
                              path=p)
    return norms


def read_plus_nrrd_frames(path: str | Path):
    """(header, frames (T, H, W) in MF orientation, file spacing (sx, sy) or None) of a PLUS NRRD.

    ``header`` is a :class:`~dc2core.io.metafile.MetaHeader` holding the per-frame fields (and
    ``UltrasoundImageOrientation``), so the metafile code reads it unchanged.
    """
    p = Path(path)
    header, data = read_nrrd_array(p)
    dim = data.ndim
    lst, dom, vec = _axes(header, dim, p)
    if len(dom) == 3 and data.shape[dom[2]] != 1:
        raise FileFormatError(f"frames must be 2-D: the third domain axis has {data.shape[dom[2]]} slices "
                              "(volume sequences are not sweeps)", path=p)
    w, h = data.shape[dom[0]], data.shape[dom[1]]
    t = data.shape[lst[0]] if lst else 1
    arr = np.transpose(data, lst + [dom[1], dom[0]] + dom[2:] + vec)
    arr = arr.reshape((t, h, w) + ((data.shape[vec[0]],) if vec else ()))
    frames = np.stack([to_gray(f) for f in arr]) if vec else arr
    if frames.dtype != np.uint8:
        frames = frames.astype(np.float32)
    fields = {}
    for key, value in header.items():
        if isinstance(value, str) and (key.startswith("Seq_Frame") or key.lower() in PLUS_KEYS):
            fields[PLUS_KEYS.get(key.lower(), key)] = value.strip()
    mh = metafile.MetaHeader(fields=fields, data_offset=0, path=p)
    flip_cols, flip_rows, _ = orientation_flips(mh)
    if flip_cols:
        frames = frames[:, :, ::-1]
    if flip_rows:
        frames = frames[:, ::-1, :]
    return mh, np.ascontiguousarray(frames), _spacing(header, dom, p)


def read_plus_nrrd_sweep(path: str | Path, *, spacing=None, image_to_probe=None, calibration=None,
                         reference=None, tracking: str = "require", invalid_tracking: str = "drop",
                         orientation_sensor: str | None = None):
    """Read a PLUS ``.igs.nrrd`` into a :class:`~dc2core.sweep.Sweep`; arguments and result as
    :func:`dc2core.io.plus.read_plus_sweep` (``meta["format"] = "plus-nrrd"``)."""
    h, frames, sp = read_plus_nrrd_frames(path)
    return plus_sweep(h, frames, fmt="plus-nrrd", file_spacing=None if sp is None else (sp, "space directions"),
                      spacing=spacing, image_to_probe=image_to_probe, calibration=calibration, reference=reference,
                      tracking=tracking, invalid_tracking=invalid_tracking, orientation_sensor=orientation_sensor)


def is_plus_nrrd(path: str | Path, *, max_bytes: int = 1 << 20) -> bool:
    """True when a NRRD's header looks like PLUS's: a ``Seq_Frame`` key/value, an ``ultrasound
    image orientation`` key, or ``space dimension: 2`` (Slicer writes 3-D space). Reads the header
    lines only (at most ``max_bytes``)."""
    with open(path, "rb") as fh:
        head = fh.read(max_bytes)
    for raw in head.split(b"\n")[1:]:
        line = raw.strip()
        if not line:
            break  # end of the header
        low = line.lower()
        if low.startswith(b"seq_frame") or low.startswith(b"ultrasound image orientation:"):
            return True
        if low.replace(b" ", b"").startswith(b"spacedimension:2"):
            return True
    return False
