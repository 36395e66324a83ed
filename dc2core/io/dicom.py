"""Ultrasound cine loops exported by a scanner as DICOM (US Multi-frame Image Storage).

What an ordinary 2D scanner gives a clinician: a multi-frame DICOM, untracked, which is exactly
what sensorless reconstruction is for (``dc2 reconstruct cine.dcm``). The header is read with
pydicom and the pixels with SimpleITK (GDCM: uncompressed, RLE, JPEG baseline / lossless /
2000 / LS, YBR colour made RGB).

- **Pixel size**: scanners put it in the *Sequence of Ultrasound Regions* (0018,6011), not in
  ``PixelSpacing``: each region has pixel bounds (``RegionLocationMinX0`` .. ``MaxY1``, inclusive),
  a data type (1: tissue), a spatial format (1: 2D) and ``PhysicalDeltaX/Y`` in the units of
  ``PhysicalUnitsX/YDirection`` (3: cm). The 2D tissue region is taken (the largest, with a warning,
  when a dual view has several) and the frames are **cropped to it**: the screen around it (the
  scanner's side panel, a grey bar, text) has no physical size. Without regions, ``PixelSpacing``
  (0028,0030: row, then column spacing, mm) is used; without either, ``spacing=`` is required
  (``--pixel-spacing``), as for a video. A given ``spacing=`` must agree with the file's (1 %).
- **Time**: ``FrameTimeVector`` (ms between frames), else ``FrameTime`` (ms), else ``CineRate``
  (frames/s); none: no timestamps.
- **Grey**: colour frames become grey (BT.601 luma), ``MONOCHROME1`` is inverted (by GDCM); 16-bit frames go
  to the 0..255 scale as for every reader (:func:`dc2core.io.read.to_bmode_scale`).
- **Refused, naming the file**: not DICOM, a 3D ultrasound volume (Enhanced US Volume), no image,
  pixel data that cannot be decoded or disagrees with the header's size, ``PALETTE COLOR``. (A
  single frame reads as one; the commands then refuse a sweep of fewer than two.)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from ._common import case_name, check_spacing, to_gray
from .plus import check_agrees, is_placeholder_spacing

__all__ = ["DICOM_SUFFIXES", "is_dicom", "read_dicom_sweep", "ultrasound_regions"]

DICOM_SUFFIXES = (".dcm", ".dicom")
#: SOP classes of 3-D ultrasound (not a 2-D cine loop).
VOLUME_SOP_CLASSES = {"1.2.840.10008.5.1.4.1.1.6.2": "Enhanced US Volume"}
#: ``PhysicalUnitsX/YDirection`` codes of lengths, and their mm (DICOM PS3.3 C.8.5.5.1.15).
LENGTH_UNITS_MM = {3: 10.0}  # 3: cm


def is_dicom(path: Path) -> bool:
    """A DICOM Part 10 file: ``DICM`` after the 128-byte preamble."""
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def ultrasound_regions(ds) -> list[dict]:
    """The Sequence of Ultrasound Regions as dicts: bounds (x0, y0, x1, y1) inclusive, the pixel
    size (mm) where the units are a length, the data type and spatial format."""
    out = []
    for k, r in enumerate(getattr(ds, "SequenceOfUltrasoundRegions", None) or []):
        try:
            bounds = tuple(int(getattr(r, f"RegionLocation{a}")) for a in ("MinX0", "MinY0", "MaxX1", "MaxY1"))
        except (AttributeError, TypeError, ValueError):
            continue
        ux, uy = getattr(r, "PhysicalUnitsXDirection", None), getattr(r, "PhysicalUnitsYDirection", None)
        dx, dy = getattr(r, "PhysicalDeltaX", None), getattr(r, "PhysicalDeltaY", None)
        mm = None
        if ux in LENGTH_UNITS_MM and uy in LENGTH_UNITS_MM and dx is not None and dy is not None:
            mm = (abs(float(dx)) * LENGTH_UNITS_MM[ux], abs(float(dy)) * LENGTH_UNITS_MM[uy])
        out.append({"index": k, "bounds": bounds, "spacing_mm": mm,
                    "data_type": getattr(r, "RegionDataType", None), "spatial_format": getattr(r, "RegionSpatialFormat", None)})
    return out


def _tissue_region(regions: list[dict], shape, p: Path):
    """(the 2D tissue region to read, a warning or None)."""
    h, w = shape
    ok = [r for r in regions if r["spacing_mm"] is not None and r["spatial_format"] == 1
          and 0 <= r["bounds"][0] <= r["bounds"][2] < w and 0 <= r["bounds"][1] <= r["bounds"][3] < h]
    tissue = [r for r in ok if r["data_type"] == 1] or ok
    if not tissue:
        return None, None
    area = [(r["bounds"][2] - r["bounds"][0] + 1) * (r["bounds"][3] - r["bounds"][1] + 1) for r in tissue]
    best = tissue[int(np.argmax(area))]
    warn = None
    if len(tissue) > 1:
        warn = (f"the file has {len(tissue)} 2D tissue regions (a dual view?): the largest, region {best['index']} "
                f"(pixels x {best['bounds'][0]}-{best['bounds'][2]}, y {best['bounds'][1]}-{best['bounds'][3]}), is read")
    return best, warn


def _frames(p: Path, ds) -> np.ndarray:
    """(T, H, W) grey frames (uint8 for 8-bit data) decoded by SimpleITK (GDCM; ``MONOCHROME1`` comes
    back inverted to black-is-zero, as it is displayed)."""
    import SimpleITK as sitk

    try:
        img = sitk.ReadImage(str(p))
    except RuntimeError as e:
        raise FileFormatError(f"cannot decode the DICOM pixel data (transfer syntax "
                              f"{getattr(ds.file_meta, 'TransferSyntaxUID', '?')}): "
                              f"{str(e).strip().splitlines()[-1]}", path=p) from e
    a = sitk.GetArrayFromImage(img)  # (T, H, W[, C])
    if img.GetDimension() == 2:
        a = a[None]
    comps = img.GetNumberOfComponentsPerPixel()
    if comps > 1 and a.ndim == 4:
        grey = np.empty(a.shape[:3], dtype=np.uint8 if a.dtype == np.uint8 else np.float32)
        for t in range(a.shape[0]):
            grey[t] = to_gray(a[t])
        a = grey
    return np.ascontiguousarray(a if a.dtype == np.uint8 else a.astype(np.float32))


def _timestamps(ds, t: int):
    vec = getattr(ds, "FrameTimeVector", None)
    if vec is not None:
        v = np.asarray([float(x) for x in vec], dtype=np.float64)
        if v.size == t and np.isfinite(v).all() and (v[1:] > 0).all():
            return np.cumsum(np.concatenate([[0.0], v[1:]])) / 1000.0
    ft = getattr(ds, "FrameTime", None)
    if ft is not None and float(ft) > 0:
        return np.arange(t) * float(ft) / 1000.0
    rate = getattr(ds, "CineRate", None) or getattr(ds, "RecommendedDisplayFrameRate", None)
    if rate is not None and float(rate) > 0:
        return np.arange(t) / float(rate)
    return None


def read_dicom_sweep(path, *, spacing=None) -> Sweep:
    """Read a DICOM ultrasound cine loop as an untracked :class:`Sweep` (module docstring)."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    p = Path(path)
    try:
        ds = pydicom.dcmread(str(p), stop_before_pixels=True, force=not is_dicom(p))
    except (InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError) as e:
        raise FileFormatError(f"cannot read it as DICOM: {e}", path=p) from e
    sop = str(getattr(ds, "SOPClassUID", ""))
    if sop in VOLUME_SOP_CLASSES:
        raise SweepError(f"a 3D ultrasound volume ({VOLUME_SOP_CLASSES[sop]}), not a 2D cine loop: dc2 reconstructs "
                         "a volume from a sweep of 2D frames", path=p)
    if "Rows" not in ds or "Columns" not in ds:
        raise FileFormatError("a DICOM without an image (no Rows / Columns): a report or a structured document?",
                              path=p)
    if str(getattr(ds, "PhotometricInterpretation", "")).upper() == "PALETTE COLOR":
        raise FileFormatError("PALETTE COLOR frames (a colour look-up table) are not ultrasound grey levels", path=p)
    n = int(getattr(ds, "NumberOfFrames", 1) or 1)
    rows, cols = int(ds.Rows), int(ds.Columns)
    frames = _frames(p, ds)
    if frames.shape != (n, rows, cols):
        raise FileFormatError(f"the pixel data decodes to {frames.shape[0]} frames of {frames.shape[2]} x "
                              f"{frames.shape[1]}, the header says {n} of {cols} x {rows}", path=p)
    notes, warnings, placeholder = [], [], None
    region, warn = _tissue_region(ultrasound_regions(ds), (rows, cols), p)
    if warn:
        warnings.append(warn)
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    if region is not None:
        x0, y0, x1, y1 = region["bounds"]
        frames = np.ascontiguousarray(frames[:, y0:y1 + 1, x0:x1 + 1])
        sp, source = region["spacing_mm"], "ultrasound region"
        if (x0, y0, x1, y1) != (0, 0, cols - 1, rows - 1):
            notes.append(f"cropped to the ultrasound region {region['index']} (pixels x {x0}-{x1}, y {y0}-{y1} of "
                         f"{cols} x {rows}): the rest of the screen has no physical size")
        check_agrees(user_sp, sp, "ultrasound region's", p)
    elif getattr(ds, "PixelSpacing", None) is not None and len(ds.PixelSpacing) == 2:
        sp, source = (float(ds.PixelSpacing[1]), float(ds.PixelSpacing[0])), "PixelSpacing"
        if is_placeholder_spacing(sp, frames.shape[1]):  # 1\1 of a screen capture, or an implausible depth
            if user_sp is not None:
                sp, source = user_sp, "spacing="
            else:
                placeholder = (f"PixelSpacing {sp[0]:g} x {sp[1]:g} mm looks like a placeholder (imaging depth "
                               f"{frames.shape[1] * sp[1]:g} mm; a screen capture's default): pass --pixel-spacing")
                notes.append(placeholder)
        else:
            check_agrees(user_sp, sp, "PixelSpacing", p)
    elif user_sp is not None:
        sp, source = user_sp, "spacing="
    else:
        raise SweepError("the DICOM gives no pixel size (no Sequence of Ultrasound Regions with a length unit, no "
                         "PixelSpacing): pass --pixel-spacing SX SY (mm; spacing=(sx, sy) in Python)", path=p)
    if min(sp) <= 0 or not np.isfinite(sp).all():
        raise FileFormatError(f"the pixel size read from the file ({sp[0]:g} x {sp[1]:g} mm) is not positive", path=p)
    modality = str(getattr(ds, "Modality", "") or "")
    if modality and modality != "US":
        notes.append(f"Modality is {modality}, not US: read as ultrasound frames all the same")
    meta = {"source": str(p), "format": "dicom", "spacing_source": source, "spacing_placeholder": bool(placeholder),
            "dicom": {"sop_class": sop, "modality": modality,
                      "transfer_syntax": str(getattr(ds.file_meta, "TransferSyntaxUID", "")),
                      "manufacturer": str(getattr(ds, "Manufacturer", "") or ""),
                      "model": str(getattr(ds, "ManufacturerModelName", "") or ""),
                      "region": None if region is None else {"index": region["index"], "bounds": list(region["bounds"])}}}
    if notes:
        meta["note"] = "; ".join(notes)
    if warnings:
        meta["read_warnings"] = warnings
    return Sweep(frames=frames, spacing=(float(sp[0]), float(sp[1])), poses=None,
                 timestamps=_timestamps(ds, frames.shape[0]),
                 name=case_name(p) if p.name.lower().endswith(DICOM_SUFFIXES) else p.name,  # IM0001, a UID
                 meta=meta)
