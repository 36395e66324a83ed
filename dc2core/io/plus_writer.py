"""Writing a :class:`Sweep` as a PLUS sequence metafile (``.igs.mha``).

The file follows PLUS conventions, so PLUS, SlicerIGT (Sequences) and SimpleITK read it:
frames (W, H, T) uint8 or float32, ``UltrasoundImageOrientation = MF``, ``ElementSpacing
= sx sy 1`` and, when the sweep is tracked, a per-frame ``ImageToReferenceTransform`` with
the pixel scale folded in (``M = F @ diag(sx, sy, 1, 1)``) and status OK.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..sweep import Sweep
from . import metafile
from ._common import pixel_to_mm
from .outputs import atomic_file, check_new_path


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip representation


def plus_fields(sweep: Sweep, frames: np.ndarray, *, compress: bool) -> tuple[dict[str, str], bytes]:
    """Header fields and data bytes for ``frames`` (T, H, W) with the geometry of ``sweep``."""
    t, hgt, wid = frames.shape
    enc, data = metafile.encode_array(frames, compress=compress)
    sx, sy = sweep.spacing
    fields = {"ObjectType": "Image", "NDims": "3", "AnatomicalOrientation": "RAI"}
    fields.update({k: enc[k] for k in ("BinaryData", "BinaryDataByteOrderMSB")})
    fields.update({"CenterOfRotation": "0 0 0", "CompressedData": enc["CompressedData"]})
    if compress:
        fields["CompressedDataSize"] = enc["CompressedDataSize"]
    fields.update({
        "DimSize": f"{wid} {hgt} {t}", "ElementNumberOfChannels": "1",
        "ElementSpacing": f"{_fmt(sx)} {_fmt(sy)} 1", "ElementType": enc["ElementType"],
        "Kinds": "domain domain list", "Offset": "0 0 0", "TransformMatrix": "1 0 0 0 1 0 0 0 1",
        "UltrasoundImageOrientation": "MF", "UltrasoundImageType": "BRIGHTNESS",
    })
    scaled = None if sweep.poses is None else sweep.poses @ pixel_to_mm(sweep.spacing)
    for k in range(t):
        pre = f"Seq_Frame{k:04d}_"
        fields[pre + "FrameNumber"] = str(k)
        if scaled is not None:
            fields[pre + "ImageToReferenceTransform"] = " ".join(_fmt(v) for v in scaled[k].ravel())
            fields[pre + "ImageToReferenceTransformStatus"] = "OK"
        if sweep.timestamps is not None:
            fields[pre + "Timestamp"] = _fmt(sweep.timestamps[k])
        fields[pre + "ImageStatus"] = "OK"
    return fields, data


def mask_path(path: str | Path) -> Path:
    """``NAME_mask.igs.mha`` for ``NAME.igs.mha``: where :func:`dc2core.io.read_sweep` looks for masks."""
    from ._common import case_name

    p = Path(path)
    name = case_name(p)
    return p.with_name(name + "_mask" + p.name[len(name):])


def write_plus_metafile(sweep: Sweep, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                        write_masks: bool = False) -> Path:
    """Write ``sweep`` as a PLUS sequence metafile; atomic (temp file + rename).

    Args:
        sweep: frames (T, H, W) uint8 or float32; poses (T, 4, 4) frame_to_world mm or None
            (then no transforms are written); timestamps (T,) s or None.
        path: target ``.mha`` file (``.igs.mha`` / ``.seq.mha`` recommended).
        overwrite: replace an existing file.
        compress: zlib-compress the voxels (``CompressedData = True``).
        write_masks: also write ``sweep.masks`` (uint8) as ``NAME_mask.igs.mha`` beside, where
            ``read_sweep(masks="auto")`` finds it.

    Returns:
        The written path.

    Raises:
        FileFormatError: the path does not end in ``.mha``, or ``write_masks`` without masks.
        OutputExistsError: the file exists and ``overwrite`` is False.
    """
    p = Path(path)
    if not p.name.lower().endswith(".mha"):
        raise FileFormatError("write_plus_metafile writes a single-file MetaImage: the name must end in .mha", path=p)
    if write_masks and sweep.masks is None:
        raise FileFormatError("write_masks=True but the sweep has no masks", path=p)
    mp = mask_path(p) if write_masks else None
    check_new_path(p, overwrite=overwrite)
    if mp is not None:
        check_new_path(mp, overwrite=overwrite)
    fields, data = plus_fields(sweep, sweep.frames, compress=compress)
    with atomic_file(p, overwrite=overwrite) as tmp:
        metafile.write_metafile(tmp, fields, data)
    if mp is not None:
        mfields, mdata = plus_fields(sweep.with_(poses=None), sweep.masks, compress=compress)
        with atomic_file(mp, overwrite=overwrite) as tmp:
            metafile.write_metafile(tmp, mfields, mdata)
    return p
