"""Ultrasound cine loops as scanners export them: DICOM US Multi-frame Image Storage, written
with pydicom (the field's DICOM library) for the reader tests.

A scanner's cine export: ``Modality = US``, ``NumberOfFrames``, ``FrameTime`` (ms, pointed to by
``FrameIncrementPointer``), the physical pixel size only in the **Sequence of Ultrasound Regions**
(``PhysicalDeltaX/Y`` in cm, ``PhysicalUnitsX/YDirection = 3``) with the region's pixel bounds, the
rest of the screen (a side panel, a colour bar) outside the region; pixels uncompressed,
RLE, or JPEG baseline per frame (YBR_FULL_422, as most scanners send colour-capable cine).
"""
from __future__ import annotations

import io

import numpy as np
import pydicom
from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.sequence import Sequence
from pydicom.uid import (JPEG2000, DeflatedExplicitVRLittleEndian, ExplicitVRBigEndian, ExplicitVRLittleEndian,
                         ImplicitVRLittleEndian, JPEG2000Lossless, JPEGBaseline8Bit, JPEGLosslessSV1, RLELossless,
                         UltrasoundMultiFrameImageStorage, generate_uid)


def region(x0, y0, x1, y1, dx_mm, dy_mm, *, data_type=1, spatial=1):
    """One item of the Sequence of Ultrasound Regions: a 2-D tissue region (pixel bounds inclusive),
    its pixel size in mm (stored in cm, as the standard has it)."""
    r = pydicom.Dataset()
    r.RegionSpatialFormat = spatial  # 1: 2D (tissue or flow)
    r.RegionDataType = data_type  # 1: tissue
    r.RegionFlags = 0
    r.RegionLocationMinX0, r.RegionLocationMinY0 = int(x0), int(y0)
    r.RegionLocationMaxX1, r.RegionLocationMaxY1 = int(x1), int(y1)
    r.PhysicalUnitsXDirection = 3  # cm
    r.PhysicalUnitsYDirection = 3
    r.PhysicalDeltaX = float(dx_mm) / 10.0
    r.PhysicalDeltaY = float(dy_mm) / 10.0
    r.ReferencePixelX0, r.ReferencePixelY0 = int((x0 + x1) // 2), int(y0)
    return r


#: ``encoding`` -> transfer syntax of :func:`write_us_cine`.
ENCODINGS = {"raw": ExplicitVRLittleEndian, "implicit": ImplicitVRLittleEndian, "big": ExplicitVRBigEndian,
             "deflate": DeflatedExplicitVRLittleEndian, "rle": RLELossless, "jpeg": JPEGBaseline8Bit,
             "jpeg-lossless": JPEGLosslessSV1, "j2k": JPEG2000Lossless, "j2k-lossy": JPEG2000}


def _sitk_encoded(frames, compressor):
    """Per-frame compressed fragments of ``frames`` as GDCM (SimpleITK's writer) encodes them:
    JPEG lossless (process 14, first-order prediction) or JPEG 2000 lossless."""
    import tempfile

    import SimpleITK as sitk

    with tempfile.TemporaryDirectory() as tmp:
        f = f"{tmp}/x.dcm"
        w = sitk.ImageFileWriter()
        w.SetFileName(f)
        w.SetUseCompression(True)
        w.SetCompressor(compressor)
        w.Execute(sitk.GetImageFromArray(frames, isVector=frames.ndim == 4))
        ds = pydicom.dcmread(f)
    from pydicom.encaps import generate_frames

    return list(generate_frames(ds.PixelData, number_of_frames=len(frames)))


def _pillow_encoded(frames, fmt, **kw):
    from PIL import Image

    parts = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f, "RGB" if f.ndim == 3 else ("I;16" if f.dtype == np.uint16 else "L")).save(
            buf, format=fmt, **kw)
        parts.append(buf.getvalue())
    return parts


def write_us_cine(path, frames, *, regions=(), frame_time_ms=33.3, encoding="raw", rgb=False, pixel_spacing=None,
                  frame_time_vector=None, photometric=None, planar=0, bits_stored=None, preamble=True,
                  sop_class=UltrasoundMultiFrameImageStorage, number_of_frames=True, attrs=None, file_meta=True):
    """Write ``frames`` (T, H, W) uint8 or uint16 (or (T, H, W, 3) with ``rgb``) as a US multi-frame DICOM.

    encoding: a key of :data:`ENCODINGS`: "raw" (explicit little endian), "implicit", "big" (explicit
    big endian, retired but still sent), "deflate", "rle", "jpeg" (baseline, 8-bit, one JPEG per frame
    by Pillow: ``photometric`` YBR_FULL_422 (4:2:2, the default for colour), YBR_FULL (4:4:4) or RGB (no
    colour transform)), "jpeg-lossless" (process 14, by GDCM), "j2k" (JPEG 2000 lossless, by GDCM),
    "j2k-lossy" (JPEG 2000, irreversible, by Pillow: YBR_ICT for colour). Uncompressed colour may be
    written colour-by-plane (``planar=1``). 16-bit frames are written with ``bits_stored`` (default 16).
    ``preamble=False`` writes no preamble (implicit VR little endian; with ``file_meta=False`` no File
    Meta either: the bare dataset, as some old exports); ``number_of_frames=False`` leaves NumberOfFrames
    out (a single-frame image); ``attrs`` are set on the dataset last (a value None deletes the attribute).
    """
    frames = np.asarray(frames)
    frames = frames.astype(np.uint16 if frames.dtype == np.uint16 else np.uint8)
    if rgb and frames.ndim == 3:
        frames = np.repeat(frames[..., None], 3, axis=-1)
    rgb = frames.ndim == 4
    t, h, w = frames.shape[:3]
    wide = frames.dtype == np.uint16
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ENCODINGS[encoding] if preamble else ImplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128 if preamble else None)
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = generate_uid(), generate_uid()
    ds.Modality, ds.PatientName, ds.PatientID = "US", "Phantom^Prostate", "DC2TEST"
    ds.Manufacturer = "DC2 test scanner"
    ds.Rows, ds.Columns = h, w
    if number_of_frames:
        ds.NumberOfFrames = t
    ds.BitsAllocated = 16 if wide else 8
    ds.BitsStored = bits_stored or ds.BitsAllocated
    ds.HighBit, ds.PixelRepresentation = ds.BitsStored - 1, 0
    ds.SamplesPerPixel = 3 if rgb else 1
    if rgb:
        ds.PlanarConfiguration = planar
    if frame_time_vector is not None:
        ds.FrameIncrementPointer = pydicom.tag.Tag(0x0018, 0x1065)
        ds.FrameTimeVector = [float(v) for v in frame_time_vector]
    elif frame_time_ms is not None:
        ds.FrameIncrementPointer = pydicom.tag.Tag(0x0018, 0x1063)
        ds.FrameTime = float(frame_time_ms)
    if regions:
        ds.SequenceOfUltrasoundRegions = Sequence(list(regions))
    if pixel_spacing is not None:
        ds.PixelSpacing = [float(pixel_spacing[1]), float(pixel_spacing[0])]  # row spacing (y), column spacing (x)
    ds.PhotometricInterpretation = photometric or ("RGB" if rgb else "MONOCHROME2")
    parts = None
    if encoding == "jpeg":
        photometric = photometric or ("YBR_FULL_422" if rgb else "MONOCHROME2")
        ds.PhotometricInterpretation = photometric
        kw = {"quality": 95}
        if rgb:
            kw.update({"keep_rgb": True} if photometric == "RGB"
                      else {"subsampling": 0 if photometric == "YBR_FULL" else 1})  # 4:4:4 or 4:2:2
        parts = _pillow_encoded(frames, "JPEG", **kw)
    elif encoding == "jpeg-lossless":
        parts = _sitk_encoded(frames, "JPEG")
    elif encoding == "j2k":
        parts = _sitk_encoded(frames, "JPEG2000")
        if rgb:
            ds.PhotometricInterpretation = photometric or "YBR_RCT"
    elif encoding == "j2k-lossy":
        parts = _pillow_encoded(frames, "JPEG2000", irreversible=True, quality_mode="rates", quality_layers=[8],
                                no_jp2=True, mct=1 if rgb else 0)
        if rgb:
            ds.PhotometricInterpretation = photometric or "YBR_ICT"
    if parts is not None:
        ds.PixelData = encapsulate(parts)
        ds["PixelData"].VR = "OB"
        if encoding in ("jpeg", "j2k-lossy"):
            ds.LossyImageCompression = "01"
    else:
        data = frames
        if rgb and planar == 1:
            data = np.ascontiguousarray(np.moveaxis(frames, -1, 1))  # (T, 3, H, W): colour by plane
        if encoding == "big" and wide:
            data = data.byteswap()
        ds.PixelData = data.tobytes()
        ds["PixelData"].VR = "OW" if wide else "OB"
        if encoding == "rle":
            ds.compress(RLELossless, frames, encoding_plugin="pydicom")
    for k, v in (attrs or {}).items():
        if v is None:
            if k in ds:
                delattr(ds, k)
        else:
            setattr(ds, k, v)
    if encoding == "big":
        ds.set_original_encoding(False, False)  # pydicom writes big endian only a dataset that was read so
        ds.save_as(str(path), enforce_file_format=True)
    elif preamble:
        ds.save_as(str(path), enforce_file_format=True)
    else:
        if not file_meta:
            ds.file_meta = FileMetaDataset()
        ds.save_as(str(path), enforce_file_format=False, implicit_vr=True, little_endian=True)
    return path


def write_us_series(folder, frames, *, regions=(), interval_s=0.05, names=None, instance=True, times="acquisition",
                    attrs=None, **kw):
    """Write ``frames`` as one series of single-frame US Images (US Image Storage), one file a frame,
    as some scanners and PACS export a loop: one SeriesInstanceUID, ``InstanceNumber`` 1.., and the
    frame's ``AcquisitionTime`` (``times="acquisition"``), ``ContentTime`` ("content") or none.
    ``names[k]`` is frame k's file name (default ``IMG{k+1:04d}.dcm``); ``attrs[k]`` (a dict) is set on
    frame k last. Returns the files in frame order."""
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series, study = generate_uid(), generate_uid()
    out = []
    for k, f in enumerate(np.asarray(frames)):
        a = {"SeriesInstanceUID": series, "StudyInstanceUID": study, "SeriesNumber": 3, "AcquisitionDate": "20240611",
             "ContentDate": "20240611"}
        if instance:
            a["InstanceNumber"] = k + 1
        t = 10 * 3600 + 59 * 60 + 59.9 + k * interval_s  # crosses a minute and an hour
        hh, rem = divmod(t, 3600)
        mm, ss = divmod(rem, 60)
        stamp = f"{int(hh):02d}{int(mm):02d}{ss:09.6f}"
        if times == "acquisition":
            a["AcquisitionTime"] = stamp
        elif times == "content":
            a["ContentTime"] = stamp
        a.update((attrs or {}).get(k, {}))
        name = names[k] if names is not None else f"IMG{k + 1:04d}.dcm"
        out.append(write_us_cine(folder / name, f[None], regions=regions, frame_time_ms=None, number_of_frames=False,
                                 sop_class="1.2.840.10008.5.1.4.1.1.6.1", attrs=a, **kw))
    return out
