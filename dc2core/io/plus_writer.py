"""Writing a :class:`Sweep` as a PLUS sequence: metafile (``.igs.mha``) or NRRD (``.igs.nrrd``).

Both follow PLUS conventions, so PLUS, SlicerIGT (Sequences) and DC2 read them: frames (W, H, T)
uint8 or float32, orientation MF, the spacing as ``ElementSpacing = sx sy 1`` (metafile) or
``space directions: (sx,0) (0,sy) none`` (NRRD), and, when the sweep is tracked, a per-frame
``ImageToReferenceTransform`` that maps pixels, the pixel scale and the sweep's non-rigid
``image_affine`` folded in (``M = F @ image_affine @ diag(sx, sy, 1, 1)``), status OK.
"""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..sweep import Sweep
from . import metafile
from ._common import case_name
from .outputs import atomic_file, check_new_path

_NRRD_TYPES = {"uint8": "uint8", "float32": "float"}


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip representation


def frame_records(sweep: Sweep, n_frames: int, *, image_status: str, transforms=None) -> list[dict[str, str]]:
    """Per-frame fields (name -> value) for ``n_frames`` frames with the geometry of ``sweep``.

    ``image_status`` is the name of the image status field: ``ImageStatus`` (metafile) or
    ``Status`` (PLUS's NRRD). ``transforms``: further per-frame transforms, ``{name: (T, 4, 4)}``
    (e.g. ``OrientationSensorToTracker``: written as ``<name>Transform``, status OK; a frame whose
    matrix is all NaN gets the identity with status INVALID, as PLUS writes a missing transform)."""
    scaled = None if sweep.poses is None else sweep.pixel_to_world()
    out = []
    for k in range(n_frames):
        rec = {"FrameNumber": str(k)}
        if scaled is not None:
            rec["ImageToReferenceTransform"] = " ".join(_fmt(v) for v in scaled[k].ravel())
            rec["ImageToReferenceTransformStatus"] = "OK"
        for name, mats in (transforms or {}).items():
            m = np.asarray(mats[k], dtype=np.float64)
            ok = bool(np.isfinite(m).all())  # an all-NaN matrix: no reading (PLUS writes identity, INVALID)
            rec[f"{name}Transform"] = " ".join(_fmt(v) for v in (m if ok else np.eye(4)).ravel())
            rec[f"{name}TransformStatus"] = "OK" if ok else "INVALID"
        if sweep.timestamps is not None:
            rec["Timestamp"] = _fmt(sweep.timestamps[k])
        rec[image_status] = "OK"
        out.append(rec)
    return out


def plus_fields(sweep: Sweep, frames: np.ndarray, *, compress: bool, transforms=None) -> tuple[dict[str, str], bytes]:
    """Metafile header fields and data bytes for ``frames`` (T, H, W) with the geometry of ``sweep``."""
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
    for k, rec in enumerate(frame_records(sweep, t, image_status="ImageStatus", transforms=transforms)):
        for name, value in rec.items():
            fields[f"Seq_Frame{k:04d}_{name}"] = value
    return fields, data


def nrrd_bytes(sweep: Sweep, frames: np.ndarray, *, compress: bool, transforms=None) -> bytes:
    """A whole PLUS ``.igs.nrrd`` file (header + data) for ``frames`` (T, H, W) with ``sweep``'s geometry.

    PLUS's layout: ``kinds: domain domain list``, ``space dimension: 2``, per-frame key/values;
    a one-frame sweep is written ``dimension: 2`` without the frame axis, as PLUS does."""
    t, hgt, wid = frames.shape
    a = np.ascontiguousarray(frames)
    if a.dtype.name not in _NRRD_TYPES:
        raise FileFormatError(f"cannot write frames of dtype {a.dtype} as PLUS NRRD (uint8 or float32)")
    sx, sy = sweep.spacing
    lines = ["NRRD0004", "# Complete NRRD file format specification at:",
             "# http://teem.sourceforge.net/nrrd/format.html", f"dimension: {3 if t > 1 else 2}",
             f"encoding: {'gz' if compress else 'raw'}", "endian: little",
             "kinds: domain domain list" if t > 1 else "kinds: domain domain",
             f"sizes: {wid} {hgt} {t}" if t > 1 else f"sizes: {wid} {hgt}", "space dimension: 2",
             f"space directions: ({_fmt(sx)},0) (0,{_fmt(sy)})" + (" none" if t > 1 else ""),
             "space origin: (0,0)", f"type: {_NRRD_TYPES[a.dtype.name]}",
             "ultrasound image orientation:=MF", "ultrasound image type:=BRIGHTNESS"]
    for k, rec in enumerate(frame_records(sweep, t, image_status="Status", transforms=transforms)):
        lines += [f"Seq_Frame{k:04d}_{name}:={value}" for name, value in rec.items()]
    data = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
    if compress:
        data = gzip.compress(data, compresslevel=1)
    return ("\n".join(lines) + "\n\n").encode("ascii") + data


def mask_path(path: str | Path) -> Path:
    """``NAME_mask.igs.mha`` for ``NAME.igs.mha``: where :func:`dc2core.io.read_sweep` looks for masks."""
    p = Path(path)
    name = case_name(p)
    return p.with_name(name + "_mask" + p.name[len(name):])


def _write(sweep: Sweep, path: Path, *, overwrite: bool, write_masks: bool, put) -> Path:
    if write_masks and sweep.masks is None:
        raise FileFormatError("write_masks=True but the sweep has no masks", path=path)
    mp = mask_path(path) if write_masks else None
    check_new_path(path, overwrite=overwrite)
    if mp is not None:
        check_new_path(mp, overwrite=overwrite)
    with atomic_file(path, overwrite=overwrite) as tmp:
        put(tmp, sweep, sweep.frames)
    if mp is not None:
        with atomic_file(mp, overwrite=overwrite) as tmp:
            put(tmp, sweep.with_(poses=None), sweep.masks)
    return path


def write_plus_metafile(sweep: Sweep, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                        write_masks: bool = False, transforms=None) -> Path:
    """Write ``sweep`` as a PLUS sequence metafile; atomic (temp file + rename).

    Args:
        sweep: frames (T, H, W) uint8 or float32; poses (T, 4, 4) frame_to_world mm or None
            (then no transforms are written); timestamps (T,) s or None; ``image_affine`` is
            folded into the written ImageToReference.
        path: target ``.mha`` file (``.igs.mha`` / ``.seq.mha`` recommended).
        overwrite: replace an existing file.
        compress: zlib-compress the voxels (``CompressedData = True``).
        write_masks: also write ``sweep.masks`` (uint8) as ``NAME_mask.igs.mha`` beside, where
            ``read_sweep(masks="auto")`` finds it.
        transforms: further per-frame transforms of the recording, ``{name: (T, 4, 4)}``, such as an
            orientation sensor's ``OrientationSensorToTracker`` (not in the mask file); an all-NaN
            matrix is a frame without it (status INVALID).

    Returns:
        The written path.

    Raises:
        FileFormatError: the path does not end in ``.mha``, or ``write_masks`` without masks.
        OutputExistsError: the file exists and ``overwrite`` is False.
    """
    p = Path(path)
    if not p.name.lower().endswith(".mha"):
        raise FileFormatError("write_plus_metafile writes a single-file MetaImage: the name must end in .mha", path=p)

    _check_transforms(sweep, transforms, p)

    def put(tmp, s, frames):
        extra = transforms if frames is sweep.frames else None  # the recording's, not the mask file's
        metafile.write_metafile(tmp, *plus_fields(s, frames, compress=compress, transforms=extra))

    return _write(sweep, p, overwrite=overwrite, write_masks=write_masks, put=put)


def _check_transforms(sweep: Sweep, transforms, path) -> None:
    for name, mats in (transforms or {}).items():
        fin = np.isfinite(mats).reshape(len(mats), -1) if np.ndim(mats) == 3 else None
        if np.shape(mats) != (sweep.n_frames, 4, 4) or not (fin.all(axis=1) | ~fin.any(axis=1)).all():
            raise FileFormatError(f"transform {name}: expected ({sweep.n_frames}, 4, 4) matrices, each finite or all "
                                  f"NaN (no reading), got shape {np.shape(mats)}", path=path)


def write_plus_nrrd(sweep: Sweep, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                    write_masks: bool = False, transforms=None) -> Path:
    """Write ``sweep`` as a PLUS ``.igs.nrrd`` sequence (PLUS's own NRRD layout); atomic.

    Arguments as :func:`write_plus_metafile`; the name must end in ``.nrrd`` (``.igs.nrrd``
    recommended), ``compress`` gzips the data (``encoding: gz``), masks go to ``NAME_mask.igs.nrrd``.
    """
    p = Path(path)
    if not p.name.lower().endswith(".nrrd"):
        raise FileFormatError("write_plus_nrrd writes an attached-data NRRD: the name must end in .nrrd", path=p)

    _check_transforms(sweep, transforms, p)

    def put(tmp, s, frames):
        extra = transforms if frames is sweep.frames else None  # the recording's, not the mask file's
        Path(tmp).write_bytes(nrrd_bytes(s, frames, compress=compress, transforms=extra))

    return _write(sweep, p, overwrite=overwrite, write_masks=write_masks, put=put)
