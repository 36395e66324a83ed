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
- **Time**: ``FrameTimeVector`` (ms between frames), else ``FrameTime`` (ms), else ``CineRate`` or
  ``RecommendedDisplayFrameRate`` (frames/s); none: no timestamps; an unusable one is ignored with a note.
- **Grey**: colour frames become grey (BT.601 luma), ``MONOCHROME1`` is inverted (by GDCM); 16-bit frames go
  to the 0..255 scale as for every reader (:func:`dc2core.io.read.to_bmode_scale`).
- **Refused, naming the file**: not DICOM, a 3D ultrasound volume (Enhanced US Volume), no image,
  a DICOMDIR (the files it lists are named), pixel data that cannot be decoded (a video transfer
  syntax: MPEG-2, H.264, HEVC), is shorter than the header's frames (a truncated copy) or disagrees
  with the header's size, ``PALETTE COLOR``, a header value that is not a number. (A single frame
  reads as one; the commands then refuse a sweep of fewer than two.)
- **Regions**: a region's bounds may overhang the image by 1 % (at least a pixel: ``MaxX1 =
  Columns``, an exclusive bound) and are clipped to it; one further outside does not belong to
  these frames (resized on export?) and is not used. A region without ``RegionSpatialFormat``
  counts as 2D when both its units are lengths; one without ``RegionDataType`` counts as tissue
  after those that say so. Where no region gives a pixel size the refusal says why for each.
- **A folder of single-frame DICOM files** (one file per frame, as some scanners and PACS export a
  loop): :func:`read_dicom_series`, one series only, ordered by ``InstanceNumber`` (else by the
  frames' acquisition / content times, else by file name, with a note), every frame the same size
  and pixel size, timestamps from the frames' acquisition (else content) times.
- A file without the preamble and File Meta (a bare dataset, as some old exports write) is read;
  without a ``.dcm`` name it is recognised by its first element (group 0008).
"""
from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from ._common import case_name, check_spacing, natural_key, to_gray
from .plus import SPACING_AGREEMENT, check_agrees, is_placeholder_spacing

__all__ = ["DICOM_SUFFIXES", "dicom_files", "dicomdir_loops", "is_dicomdir", "is_bare_dicom", "is_dicom", "read_dicom_series",
           "read_dicom_sweep", "ultrasound_regions"]

DICOM_SUFFIXES = (".dcm", ".dicom")
#: SOP classes of 3-D ultrasound (not a 2-D cine loop).
VOLUME_SOP_CLASSES = {"1.2.840.10008.5.1.4.1.1.6.2": "Enhanced US Volume"}
#: Media Storage Directory (a DICOMDIR: the index of a disc or an export folder, no image).
DICOMDIR_SOP_CLASS = "1.2.840.10008.1.3.10"
#: Transfer syntaxes that hold the loop as a video stream (MPEG-2, MPEG-4 AVC/H.264, HEVC/H.265):
#: GDCM does not decode them.
VIDEO_TRANSFER_SYNTAX_PREFIX = "1.2.840.10008.1.2.4.10"
#: ``PhysicalUnitsX/YDirection`` codes of lengths, and their mm (DICOM PS3.3 C.8.5.5.1.15).
LENGTH_UNITS_MM = {3: 10.0}  # 3: cm
#: The other unit codes, for messages.
UNIT_NAMES = {0: "none", 1: "percent", 2: "dB", 3: "cm", 4: "seconds", 5: "hertz", 6: "dB/s", 7: "cm/s", 8: "cm2",
              9: "cm2/s", 10: "cm3", 11: "cm3/s", 12: "degrees"}
#: How far a region's bounds may lie past the image (fraction of its size; at least one pixel:
#: an exclusive ``MaxX1 = Columns``) before the region is taken for another image size's.
REGION_OVERHANG = 0.01
_NATIVE = ("1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2")  # uncompressed, not deflated
RLELossless = "1.2.840.10008.1.2.5"


def is_dicom(path: Path) -> bool:
    """A DICOM Part 10 file: ``DICM`` after the 128-byte preamble."""
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def is_bare_dicom(path: Path) -> bool:
    """A DICOM dataset written without the preamble (old exports, some PACS): it starts with an
    element of the File Meta (group 0002) or, without one, of group 0008 (identification), in
    explicit or implicit VR little endian."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return False
    if len(head) < 8 or head[:2] not in (b"\x02\x00", b"\x08\x00") or head[3] != 0:  # (0002|0008,00xx)
        return False
    vr = head[4:6]
    return (vr.isalpha() and vr.isupper()) or int.from_bytes(head[4:8], "little") < 0x10000


def dicom_files(folder: Path) -> list[Path]:
    """The DICOM files of ``folder`` (``.dcm`` / ``.dicom``, or DICOM content under any name, as on a
    disc: ``IM000001``), sorted naturally; hidden files and the DICOMDIR index left out."""
    out = []
    for f in Path(folder).iterdir():
        low = f.name.lower()
        if (f.is_file() and not low.startswith(".") and low != "dicomdir"
                and (low.endswith(DICOM_SUFFIXES) or is_dicom(f) or is_bare_dicom(f))):
            out.append(f)
    return sorted(out, key=lambda f: natural_key(f.name))


def image_frames(path: Path) -> int:
    """How many frames a DICOM file's image holds (``NumberOfFrames``, 1 without it); 0 for a file that
    holds no image (a report, a DICOMDIR); -1 for one that cannot be read as DICOM (its reader will
    say why). Reads the header only."""
    try:
        ds, _ = _read_header(Path(path))
    except FileFormatError:
        return -1
    if "DirectoryRecordSequence" in ds:
        return 0
    if "Rows" not in ds:  # a report or a presentation state names its SOP class; a broken file may name nothing
        return 0 if str(getattr(ds, "SOPClassUID", "") or "") else -1
    try:
        return max(1, int(getattr(ds, "NumberOfFrames", 1) or 1))
    except (TypeError, ValueError):
        return 1


def _ts_name(uid) -> str:
    from pydicom.uid import UID

    uid = str(uid or "")
    name = UID(uid).name if uid else ""
    return f"{name} ({uid})" if name and name != uid else (uid or "unknown")


def _get(ds, name, p, what="number"):
    """``ds.name`` (None when absent or empty); a value pydicom cannot convert is refused naming it."""
    try:
        v = getattr(ds, name, None)
    except (ValueError, TypeError, OverflowError) as e:
        raise FileFormatError(f"{name} is not a valid {what}: {e}", path=p) from e
    return None if v is None or v == "" else v


def _number(ds, name, notes) -> float | None:
    """An optional number (FrameTime, CineRate, ...): a broken one is ignored with a note."""
    try:
        v = getattr(ds, name, None)
        return None if v is None or v == "" else float(v)
    except (ValueError, TypeError, OverflowError) as e:
        notes.append(f"{name} is not a number ({e}): ignored")
        return None


def _read_header(p: Path):
    """(dataset without its pixels, (declared length, bytes present) of an uncompressed Pixel Data or None)."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        with open(p, "rb") as fh:
            ds = pydicom.dcmread(fh, stop_before_pixels=True, force=not is_dicom(p))
            extent = _pixel_data_extent(fh, ds, os.fstat(fh.fileno()).st_size)
    except (InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError, AttributeError) as e:
        raise FileFormatError(f"cannot read it as DICOM: {e}", path=p) from e
    return ds, extent


def _pixel_data_extent(fh, ds, size):
    """Where pydicom stopped (before Pixel Data): its declared length and the bytes the file still
    holds, for an uncompressed transfer syntax; None otherwise."""
    ts = str(getattr(ds.file_meta, "TransferSyntaxUID", "") or "")
    if not ts:  # a bare dataset: the encoding pydicom found in its element headers
        implicit, little = getattr(ds, "original_encoding", (True, True))
        ts = _NATIVE[0] if implicit is not False else (_NATIVE[1] if little is not False else _NATIVE[2])
    if ts not in _NATIVE:
        return None
    pos = fh.tell()
    head = fh.read(12)
    little = ts != "1.2.840.10008.1.2.2"
    order = "little" if little else "big"
    if len(head) < 8 or int.from_bytes(head[:2], order) != 0x7FE0 or int.from_bytes(head[2:4], order) != 0x0010:
        return None
    if ts == "1.2.840.10008.1.2":  # implicit VR: tag, 4-byte length
        length, start = int.from_bytes(head[4:8], order), pos + 8
    elif head[4:6] in (b"OB", b"OW", b"OF", b"UN", b"OD", b"OL", b"OV"):
        length, start = int.from_bytes(head[8:12], order), pos + 12
    else:
        length, start = int.from_bytes(head[6:8], order), pos + 8
    if length == 0xFFFFFFFF:  # encapsulated under a native transfer syntax: GDCM will say
        return None
    return length, max(0, size - start)


def _check_pixel_bytes(extent, ds, n, rows, cols, p):
    if extent is None:
        return
    bits = int(_get(ds, "BitsAllocated", p) or 8)
    spp = int(_get(ds, "SamplesPerPixel", p) or 1)
    per_frame = rows * cols * spp * bits / 8
    need = int(np.ceil(n * per_frame))
    have = min(extent)
    if have < need:
        whole = int(have // per_frame) if per_frame else 0
        raise FileFormatError(f"the pixel data holds {have} bytes, the header's {n} frames of {cols} x {rows} "
                              f"({spp} x {bits} bits a pixel) need {need}: the file is truncated (an interrupted "
                              f"copy?) or NumberOfFrames is wrong ({whole} whole frames are there)", path=p)


#: SOP classes of 2-D ultrasound cine loops (US Multi-frame Image, and its retired predecessor).
CINE_SOP_CLASSES = ("1.2.840.10008.5.1.4.1.1.3.1", "1.2.840.10008.5.1.4.1.1.3")


def is_dicomdir(path) -> bool:
    """Whether ``path`` is a DICOMDIR (a Media Storage Directory), whatever its name."""
    import pydicom

    p = Path(path)
    try:
        ds = pydicom.dcmread(str(p), stop_before_pixels=True, force=not is_dicom(p),
                             specific_tags=["DirectoryRecordSequence"])
        sop = str(getattr(ds.file_meta, "MediaStorageSOPClassUID", "") or "")
    except Exception:  # noqa: BLE001 - anything unreadable is not one
        return False
    return sop == DICOMDIR_SOP_CLASS or "DirectoryRecordSequence" in ds


def _image_records(ds):
    """(file ID parts, referenced SOP class) of each IMAGE record of a DICOMDIR that names a file."""
    for r in getattr(ds, "DirectoryRecordSequence", None) or []:
        fid = getattr(r, "ReferencedFileID", None)
        if fid is None or str(getattr(r, "DirectoryRecordType", "")).upper() not in ("IMAGE", ""):
            continue
        yield ([str(fid)] if isinstance(fid, str) else [str(x) for x in fid],
               str(getattr(r, "ReferencedSOPClassUIDInFile", "") or ""))


def dicomdir_loops(dicomdir) -> list[tuple[str, Path]]:
    """The ultrasound cine loops a DICOMDIR indexes (the index of a CD / PACS export: ``DICOMDIR`` at
    the top, the images under ``DICOM/PA.../ST.../SE.../IM...``): (a case name from the file's path
    below the DICOMDIR, the file), in the index's order. Only records whose file holds a US
    Multi-frame image are taken (single frames, reports and other modalities are not sweeps).

    Raises:
        FileFormatError: not a readable DICOMDIR, or a file it lists is missing.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    p = Path(dicomdir)
    try:
        ds = pydicom.dcmread(str(p), force=not is_dicom(p))
    except (InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError, AttributeError) as e:
        raise FileFormatError(f"cannot read it as a DICOMDIR: {e}", path=p) from e
    if "DirectoryRecordSequence" not in ds:
        raise FileFormatError("not a DICOMDIR (no Directory Record Sequence)", path=p)
    out = []
    for parts, sop in _image_records(ds):
        if sop not in CINE_SOP_CLASSES:
            continue
        f = p.parent.joinpath(*parts)
        if not f.is_file():  # media file IDs are upper case; a copy to another file system may change that
            alt = [c for c in f.parent.glob("*") if c.name.lower() == f.name.lower()] if f.parent.is_dir() else []
            if not alt:
                raise FileFormatError(f"it lists {'/'.join(parts)}, which is not there (an incomplete copy of the "
                                      "export?)", path=p)
            f = alt[0]
        out.append(("_".join(parts), f))
    return out


def _dicomdir_listing(ds, p: Path) -> str:
    """The image files a DICOMDIR lists (paths beside it, their SOP class), for a refusal."""
    from pydicom.uid import UID

    items = []
    for parts, sop in _image_records(ds):
        items.append((sop != "1.2.840.10008.5.1.4.1.1.3.1", str(p.parent.joinpath(*parts)),
                      UID(sop).name if sop else "?"))
    if not items:
        return "it lists no image files"
    items.sort()  # US multi-frame (cine loops) first
    shown = "; ".join(f"{f} ({sop})" for _, f, sop in items[:6])
    return f"it lists {len(items)} image files: {shown}" + ("; ..." if len(items) > 6 else "")


def ultrasound_regions(ds) -> list[dict]:
    """The Sequence of Ultrasound Regions as dicts: bounds (x0, y0, x1, y1) inclusive, the pixel
    size (mm) where the units are a length, the units, the data type and spatial format."""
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
        out.append({"index": k, "bounds": bounds, "spacing_mm": mm, "units": (ux, uy),
                    "data_type": getattr(r, "RegionDataType", None), "spatial_format": getattr(r, "RegionSpatialFormat", None)})
    return out


def _unit(u) -> str:
    return "missing" if u is None else UNIT_NAMES.get(u, f"code {u}")


def _tissue_region(regions: list[dict], shape):
    """(the 2D tissue region to read with its bounds clipped to the image, warnings, notes, why each
    other region gives no pixel size)."""
    h, w = shape
    ok, why, notes = [], [], []
    for r in regions:
        x0, y0, x1, y1 = r["bounds"]
        if r["spacing_mm"] is None:
            why.append(f"region {r['index']} has units {_unit(r['units'][0])} x {_unit(r['units'][1])}, not lengths")
        elif r["spatial_format"] not in (1, None):
            why.append(f"region {r['index']} is not 2D (RegionSpatialFormat {r['spatial_format']})")
        elif x0 > x1 or y0 > y1:
            why.append(f"region {r['index']} has bounds x {x0}-{x1}, y {y0}-{y1} (minimum past maximum)")
        elif x1 - (w - 1) > max(1, REGION_OVERHANG * w) or y1 - (h - 1) > max(1, REGION_OVERHANG * h):
            why.append(f"region {r['index']} (pixels x {x0}-{x1}, y {y0}-{y1}) lies outside the {w} x {h} frames: "
                       "the regions are not these frames' (resized on export?)")
        else:
            c = dict(r, bounds=(x0, y0, min(x1, w - 1), min(y1, h - 1)))
            if c["bounds"] != r["bounds"]:
                notes.append(f"region {r['index']}'s bounds (x {x0}-{x1}, y {y0}-{y1}) overhang the {w} x {h} frames: "
                             "clipped to them")
            ok.append(c)
    tissue = ([r for r in ok if r["data_type"] == 1] or [r for r in ok if r["data_type"] is None] or ok)
    if not tissue:
        return None, [], [], why
    area = [(r["bounds"][2] - r["bounds"][0] + 1) * (r["bounds"][3] - r["bounds"][1] + 1) for r in tissue]
    best = tissue[int(np.argmax(area))]
    warnings = []
    if len(tissue) > 1:
        warnings.append(f"the file has {len(tissue)} 2D tissue regions (a dual view?): the largest, region "
                        f"{best['index']} (pixels x {best['bounds'][0]}-{best['bounds'][2]}, y {best['bounds'][1]}-"
                        f"{best['bounds'][3]}), is read")
    return best, warnings, [n for n in notes if f"region {best['index']}'s" in n], why


def _pixel_size(ds, rows: int, cols: int, user_sp, p: Path) -> dict:
    """Where the frames' pixel size comes from: the crop bounds, (sx, sy) mm, its source, notes,
    warnings and a placeholder note (see the module docstring)."""
    notes, placeholder = [], None
    regions = ultrasound_regions(ds)
    region, warnings, rnotes, why = _tissue_region(regions, (rows, cols))
    notes += rnotes
    bounds = (0, 0, cols - 1, rows - 1)
    ps = _get(ds, "PixelSpacing", p, "pair of numbers")
    if region is not None:
        bounds = region["bounds"]
        sp, source = region["spacing_mm"], "ultrasound region"
        if bounds != (0, 0, cols - 1, rows - 1):
            notes.append(f"cropped to the ultrasound region {region['index']} (pixels x {bounds[0]}-{bounds[2]}, y "
                         f"{bounds[1]}-{bounds[3]} of {cols} x {rows}): the rest of the screen has no physical size")
        check_agrees(user_sp, sp, "ultrasound region's", p)
    elif ps is not None and len(ps) == 2:
        sp, source = (float(ps[1]), float(ps[0])), "PixelSpacing"
        if why:
            notes.append("no ultrasound region gives a pixel size (" + "; ".join(why) + "): PixelSpacing is used")
        if is_placeholder_spacing(sp, rows):  # 1\1 of a screen capture, or an implausible depth
            if user_sp is not None:
                sp, source = user_sp, "spacing="
            else:
                placeholder = (f"PixelSpacing {sp[0]:g} x {sp[1]:g} mm looks like a placeholder (imaging depth "
                               f"{rows * sp[1]:g} mm; a screen capture's default): pass --pixel-spacing")
                notes.append(placeholder)
        else:
            check_agrees(user_sp, sp, "PixelSpacing", p)
    elif user_sp is not None:
        sp, source = user_sp, "spacing="
        if why:
            notes.append("no ultrasound region gives a pixel size (" + "; ".join(why) + ")")
    else:
        have = (f"its {len(regions)} ultrasound region(s) give none: " + "; ".join(why) if why
                else "no Sequence of Ultrasound Regions with a length unit")
        raise SweepError(f"the DICOM gives no pixel size ({have}; no PixelSpacing): pass --pixel-spacing SX SY (mm; "
                         "spacing=(sx, sy) in Python)", path=p)
    if min(sp) <= 0 or not np.isfinite(sp).all():
        raise FileFormatError(f"the pixel size read from the file ({sp[0]:g} x {sp[1]:g} mm) is not positive", path=p)
    return {"bounds": bounds, "spacing": (float(sp[0]), float(sp[1])), "source": source, "notes": notes,
            "warnings": warnings, "placeholder": placeholder,
            "region": None if region is None else {"index": region["index"], "bounds": list(bounds)}}


def _image_header(ds, extent, p: Path):
    """(frames, rows, columns) of an image dataset; what is not one is refused, saying what it is."""
    sop = str(getattr(ds, "SOPClassUID", "") or getattr(ds.file_meta, "MediaStorageSOPClassUID", "") or "")
    if sop == DICOMDIR_SOP_CLASS or "DirectoryRecordSequence" in ds:
        raise FileFormatError("a DICOMDIR (the index of a DICOM disc or export folder), not an image: pass the cine "
                              f"loop's own file; {_dicomdir_listing(ds, p)}", path=p)
    if sop in VOLUME_SOP_CLASSES:
        raise SweepError(f"a 3D ultrasound volume ({VOLUME_SOP_CLASSES[sop]}), not a 2D cine loop: dc2 reconstructs "
                         "a volume from a sweep of 2D frames", path=p)
    if "Rows" not in ds or "Columns" not in ds:
        raise FileFormatError("a DICOM without an image (no Rows / Columns): a report or a structured document?",
                              path=p)
    if str(getattr(ds, "PhotometricInterpretation", "")).upper() == "PALETTE COLOR":
        raise FileFormatError("PALETTE COLOR frames (a colour look-up table) are not ultrasound grey levels", path=p)
    nf = _get(ds, "NumberOfFrames", p, "whole number")
    try:
        n = int(nf) if nf is not None else 1
    except (ValueError, TypeError) as e:
        raise FileFormatError(f"NumberOfFrames {nf!r} is not a whole number", path=p) from e
    n = max(n, 1)
    rows, cols = int(_get(ds, "Rows", p) or 0), int(_get(ds, "Columns", p) or 0)
    if rows < 1 or cols < 1:
        raise FileFormatError(f"the header gives an empty image ({cols} x {rows} pixels)", path=p)
    _check_pixel_bytes(extent, ds, n, rows, cols, p)
    return n, rows, cols


def _decode(p: Path, ds, n: int, rows: int, cols: int, bounds, spacing_hint=None) -> np.ndarray:
    """(T, H, W) grey frames cropped to ``bounds`` (x0, y0, x1, y1, inclusive), uint8 for 8-bit data,
    else float32, decoded by SimpleITK (GDCM; ``MONOCHROME1`` comes back inverted to black-is-zero, as
    it is displayed). Colour is made grey frame by frame from GDCM's buffer: no second full copy."""
    import SimpleITK as sitk

    ts = str(getattr(ds.file_meta, "TransferSyntaxUID", "") or "")
    if ts.startswith(VIDEO_TRANSFER_SYNTAX_PREFIX):
        hint = "" if spacing_hint is None else f" {spacing_hint[0]:g} {spacing_hint[1]:g}"
        raise FileFormatError(f"the loop is stored as a video stream ({_ts_name(ts)}), which dc2 does not decode "
                              "from a DICOM: export it from the scanner or PACS uncompressed, RLE or JPEG, or save the "
                              f"video stream as a file and pass that with --pixel-spacing{hint or ' SX SY'}", path=p)
    spp, bits = int(_get(ds, "SamplesPerPixel", p) or 1), int(_get(ds, "BitsAllocated", p) or 8)
    img = None
    if ts == RLELossless and spp > 1 and bits > 8:  # GDCM mixes up the byte segments of wide colour RLE
        import pydicom

        a = pydicom.dcmread(str(p), force=True).pixel_array.reshape(n, rows, cols, spp)
        comps = spp
    else:
        try:
            img = sitk.ReadImage(str(p))
        except RuntimeError as e:
            raise FileFormatError(f"cannot decode the DICOM pixel data (transfer syntax {_ts_name(ts)}): "
                                  f"{str(e).strip().splitlines()[-1]}{_fragments_note(p, n)}", path=p) from e
        a = sitk.GetArrayViewFromImage(img)  # (T, H, W[, C]), GDCM's buffer: valid while img lives
        comps = img.GetNumberOfComponentsPerPixel()
        if img.GetDimension() == 2:
            a = a[None]
    shape = a.shape[:3] if comps > 1 else a.shape
    if tuple(shape) != (n, rows, cols):
        raise FileFormatError(f"the pixel data decodes to {shape[0]} frames of {shape[2]} x {shape[1]}, the header "
                              f"says {n} of {cols} x {rows}", path=p)
    x0, y0, x1, y1 = bounds
    a = a[:, y0:y1 + 1, x0:x1 + 1]
    if comps > 1:
        out = np.empty(a.shape[:3], dtype=np.uint8 if a.dtype == np.uint8 else np.float32)
        for t in range(a.shape[0]):
            out[t] = to_gray(a[t])
    else:
        out = np.array(a, dtype=np.uint8 if a.dtype == np.uint8 else np.float32)  # one copy, cropped
    del a, img
    return out


def _fragments_note(p: Path, n: int) -> str:
    """Why GDCM could not decode compressed frames, where the file says: the pixel data ends early
    (a truncated file) or holds fewer fragments than NumberOfFrames."""
    import warnings

    try:
        import pydicom
        from pydicom.encaps import generate_fragments

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = pydicom.dcmread(str(p), force=True)
        if not ds.file_meta.TransferSyntaxUID.is_encapsulated:
            return ""
        if "PixelData" not in ds:
            return " (the compressed pixel data ends before its end marker: a truncated file?)"
        k = sum(1 for _ in generate_fragments(ds.PixelData)) - 1  # the first item is the offset table
    except Exception:  # only an explanation: the decode error stands
        return ""
    if k < n:
        return (f" (the compressed pixel data holds {k} fragment(s), NumberOfFrames says {n}: a truncated file or a "
                "wrong NumberOfFrames)")
    return ""


def _timestamps(ds, t: int, notes: list):
    try:
        vec = getattr(ds, "FrameTimeVector", None)  # one value: a number, not a list
        vec = [vec] if isinstance(vec, (str, float, int)) else vec
        v = None if vec is None else np.asarray([float(x) for x in vec], dtype=np.float64)
    except (ValueError, TypeError) as e:
        notes.append(f"FrameTimeVector is not numbers ({e}): ignored")
        v = None
    if v is not None:
        if v.size == t and np.isfinite(v).all() and (v[1:] > 0).all():
            return np.cumsum(np.concatenate([[0.0], v[1:]])) / 1000.0
        notes.append(f"FrameTimeVector ({v.size} values for {t} frames"
                     + ("" if v.size != t else ", not all positive after the first") + "): ignored")
    ft = _number(ds, "FrameTime", notes)
    if ft is not None and ft > 0:
        return np.arange(t) * ft / 1000.0
    for name in ("CineRate", "RecommendedDisplayFrameRate"):
        rate = _number(ds, name, notes)
        if rate is not None and rate > 0:
            return np.arange(t) / rate
    return None


def _meta(p: Path, ds, fmt: str, px: dict, notes: list) -> dict:
    sop = str(getattr(ds, "SOPClassUID", "") or "")
    modality = str(getattr(ds, "Modality", "") or "")
    if modality and modality != "US":
        notes.append(f"Modality is {modality}, not US: read as ultrasound frames all the same")
    meta = {"source": str(p), "format": fmt, "spacing_source": px["source"],
            "spacing_placeholder": bool(px["placeholder"]),
            "dicom": {"sop_class": sop, "modality": modality,
                      "transfer_syntax": str(getattr(ds.file_meta, "TransferSyntaxUID", "")),
                      "manufacturer": str(getattr(ds, "Manufacturer", "") or ""),
                      "model": str(getattr(ds, "ManufacturerModelName", "") or ""),
                      "region": px["region"],
                      # the keys a fusion pipeline matches the patient's MRI study by; no name, ID or date
                      **{key: str(getattr(ds, attr, "") or "") or None for key, attr in (
                          ("study_instance_uid", "StudyInstanceUID"), ("series_instance_uid", "SeriesInstanceUID"),
                          ("sop_instance_uid", "SOPInstanceUID"))}}}
    if notes:
        meta["note"] = "; ".join(notes)
    if px["warnings"]:
        meta["read_warnings"] = list(px["warnings"])
    return meta


def read_dicom_sweep(path, *, spacing=None) -> Sweep:
    """Read a DICOM ultrasound cine loop as an untracked :class:`Sweep` (module docstring)."""
    p = Path(path)
    ds, extent = _read_header(p)
    n, rows, cols = _image_header(ds, extent, p)
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    px = _pixel_size(ds, rows, cols, user_sp, p)
    frames = _decode(p, ds, n, rows, cols, px["bounds"], px["spacing"])
    notes = list(px["notes"])
    timestamps = _timestamps(ds, frames.shape[0], notes)
    return Sweep(frames=frames, spacing=px["spacing"], poses=None, timestamps=timestamps,
                 name=case_name(p) if p.name.lower().endswith(DICOM_SUFFIXES) else p.name,  # IM0001, a UID
                 meta=_meta(p, ds, "dicom", px, notes))


def _parse_time(tm: str) -> float:
    """Seconds since midnight of a TM value (``HHMMSS.FFFFFF``, fields after HH optional; the old
    ``HH:MM:SS`` too)."""
    s = tm.strip().replace(":", "")
    whole, _, frac = s.partition(".")
    if not whole.isdigit() or len(whole) not in (2, 4, 6) or (frac and not frac.isdigit()):
        raise ValueError(f"not a DICOM time: {tm!r}")
    hh, mm, ss = int(whole[:2]), int(whole[2:4] or 0), int(whole[4:6] or 0)
    return hh * 3600 + mm * 60 + ss + (float("0." + frac) if frac else 0.0)


def _frame_time(ds) -> tuple[str, tuple[int, float]] | None:
    """(which attribute, (day from 2000-01-01, seconds of the day)) of a single frame's acquisition
    (else content) time, with its date where there is one (a loop over midnight stays in order); None
    without a readable one. Days and seconds are kept apart: differences keep their microseconds."""
    def day(d):
        d = str(d or "").strip()
        return (datetime.strptime(d, "%Y%m%d") - datetime(2000, 1, 1)).days if len(d) == 8 and d.isdigit() else None

    try:
        dt = str(getattr(ds, "AcquisitionDateTime", "") or "").strip()
        if len(dt) >= 10 and dt[:8].isdigit():
            clock = dt[8:].split("+")[0].split("-")[0]  # a UTC offset is the same for the series
            return "AcquisitionDateTime", (day(dt[:8]), _parse_time(clock))
        for tm, da in (("AcquisitionTime", "AcquisitionDate"), ("ContentTime", "ContentDate")):
            t = str(getattr(ds, tm, "") or "").strip()
            if t:
                days = (day(getattr(ds, da, "")), day(getattr(ds, "StudyDate", "")))
                d = next((x for x in days if x is not None), 0)
                return tm, (d, _parse_time(t))
    except (ValueError, TypeError, OverflowError):
        return None
    return None


def read_dicom_series(folder, *, spacing=None) -> Sweep:
    """Read a folder holding one single-frame DICOM file per frame (one series) as an untracked
    :class:`Sweep` (module docstring). Refused, naming the file or the folder: several series,
    multi-frame files among them (pass the loop itself), frames of different sizes or pixel sizes."""
    folder = Path(folder)
    files = dicom_files(folder)
    if not files:
        dicomdir = next((f for f in folder.iterdir() if f.name.upper() == "DICOMDIR" and f.is_file()), None)
        if dicomdir is not None:
            ds, _ = _read_header(dicomdir)
            raise FileFormatError("holds a DICOMDIR (the index of a DICOM disc or export) and no DICOM files of its "
                                  f"own: pass the cine loop's file; {_dicomdir_listing(ds, dicomdir)}", path=folder)
        raise FileFormatError("holds no DICOM files", path=folder)
    user_sp = None if spacing is None else check_spacing(spacing, path=folder)
    images, skipped, multi = [], [], []
    for f in files:
        ds, extent = _read_header(f)
        if "Rows" not in ds or "DirectoryRecordSequence" in ds:
            skipped.append(f.name)  # a report, a presentation state beside the frames
            continue
        n, rows, cols = _image_header(ds, extent, f)
        (multi if n > 1 else images).append((f, ds, rows, cols))
    if multi:
        listed = ", ".join(f.name for f, *_ in multi[:5]) + (", ..." if len(multi) > 5 else "")
        raise SweepError(f"holds multi-frame DICOM files (cine loops: {listed}): pass a loop's file itself; a folder "
                         "is read as a series of single-frame files (`dc2 batch --recursive` runs a folder's loops)", path=folder)
    if not images:
        raise FileFormatError(f"its DICOM files hold no image ({', '.join(skipped[:5])})", path=folder)
    series: dict[str, list] = {}
    for item in images:
        series.setdefault(str(getattr(item[1], "SeriesInstanceUID", "") or "?"), []).append(item)
    if len(series) > 1:
        desc = "; ".join(f"series {getattr(v[0][1], 'SeriesNumber', '?')} {uid}"
                         + (f" {v[0][1].SeriesDescription!r}" if getattr(v[0][1], "SeriesDescription", "") else "")
                         + f": {len(v)} file(s), e.g. {v[0][0].name}" for uid, v in series.items())
        raise SweepError(f"holds {len(series)} DICOM series ({desc}): a sweep is one series; put each in its own "
                         "folder", path=folder)
    notes = [f"{len(skipped)} DICOM file(s) without an image skipped ({', '.join(skipped[:3])})"] if skipped else []

    def numbers(key):
        vals = [key(ds) for _, ds, _, _ in images]
        return vals if None not in vals and len(set(vals)) == len(vals) else None

    def instance(ds):
        try:
            v = getattr(ds, "InstanceNumber", None)
            return None if v is None or v == "" else int(v)
        except (ValueError, TypeError):
            return None

    times = [_frame_time(ds) for _, ds, _, _ in images]
    by_instance = numbers(instance)
    one_kind = None not in times and len({t[0] for t in times}) == 1
    by_time = [t[1] for t in times] if one_kind and len({t[1] for t in times}) == len(times) else None
    if by_instance is not None:
        order, sorted_by = sorted(range(len(images)), key=by_instance.__getitem__), "InstanceNumber"
    elif by_time is not None:
        order, sorted_by = sorted(range(len(images)), key=by_time.__getitem__), times[0][0]
    else:
        order, sorted_by = range(len(images)), "file name"
        notes.append("the files have no distinct InstanceNumber or acquisition / content times: frames in file-name "
                     "order")
    images = [images[k] for k in order]
    times = [times[k] for k in order]
    f0, ds0, rows, cols = images[0]
    px = _pixel_size(ds0, rows, cols, user_sp, f0)
    x0, y0, x1, y1 = px["bounds"]
    frames = None
    for k, (f, ds, r, c) in enumerate(images):
        if (r, c) != (rows, cols):
            raise SweepError(f"frame {k} ({f.name}) is {c} x {r} pixels, the first ({f0.name}) {cols} x {rows}: "
                             "a sweep's frames are one size", path=folder)
        if k:
            pk = _pixel_size(ds, r, c, user_sp, f)
            if pk["bounds"] != px["bounds"] or max(abs(a / b - 1) for a, b in zip(pk["spacing"], px["spacing"])) \
                    > SPACING_AGREEMENT:
                raise SweepError(f"frame {k} ({f.name}) has pixel size {pk['spacing'][0]:.6g} x {pk['spacing'][1]:.6g} "
                                 f"mm in pixels x {pk['bounds'][0]}-{pk['bounds'][2]}, y {pk['bounds'][1]}-"
                                 f"{pk['bounds'][3]}; the first ({f0.name}) {px['spacing'][0]:.6g} x "
                                 f"{px['spacing'][1]:.6g} mm in x {x0}-{x1}, y {y0}-{y1}: the depth or zoom changed "
                                 "within the series", path=folder)
        fr = _decode(f, ds, 1, r, c, px["bounds"], px["spacing"])
        if frames is None:
            frames = np.empty((len(images),) + fr.shape[1:], dtype=fr.dtype)
        elif fr.dtype != frames.dtype:
            raise SweepError(f"frame {k} ({f.name}) has {fr.dtype} pixels, the first {frames.dtype}", path=folder)
        frames[k] = fr[0]
    timestamps = None
    if one_kind:
        (d0, s0) = times[0][1]
        ts = np.array([(d - d0) * 86400.0 + (sec - s0) for _, (d, sec) in times])
        if (np.diff(ts) > 0).all():
            timestamps = ts
        else:
            notes.append(f"the frames' {times[0][0]} values do not increase in {sorted_by} order: no timestamps")
    else:
        notes.append("not every frame has an acquisition or content time: no timestamps")
    meta = _meta(folder, ds0, "dicom-series", px, list(px["notes"]) + notes)
    meta["dicom"]["files"] = len(images)
    meta["dicom"]["sorted_by"] = sorted_by
    return Sweep(frames=frames, spacing=px["spacing"], poses=None, timestamps=timestamps, name=folder.name,
                 meta=meta)
