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
from pydicom.uid import (ExplicitVRLittleEndian, JPEGBaseline8Bit, RLELossless, UltrasoundMultiFrameImageStorage,
                         generate_uid)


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


def write_us_cine(path, frames, *, regions=(), frame_time_ms=33.3, encoding="raw", rgb=False, pixel_spacing=None,
                  frame_time_vector=None):
    """Write ``frames`` (T, H, W) uint8 (or (T, H, W, 3) with ``rgb``) as a US multi-frame DICOM.

    encoding: "raw" (explicit little endian), "rle" or "jpeg" (baseline, 8-bit, one JPEG per frame).
    """
    frames = np.asarray(frames, dtype=np.uint8)
    if rgb and frames.ndim == 3:
        frames = np.repeat(frames[..., None], 3, axis=-1)
    t, h, w = frames.shape[:3]
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UltrasoundMultiFrameImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = {"raw": ExplicitVRLittleEndian, "rle": RLELossless, "jpeg": JPEGBaseline8Bit}[encoding]
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = generate_uid(), generate_uid()
    ds.Modality, ds.PatientName, ds.PatientID = "US", "Phantom^Prostate", "DC2TEST"
    ds.Manufacturer = "DC2 test scanner"
    ds.Rows, ds.Columns, ds.NumberOfFrames = h, w, t
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
    ds.SamplesPerPixel = 3 if rgb else 1
    if rgb:
        ds.PlanarConfiguration = 0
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
    if encoding == "jpeg":
        from PIL import Image

        ds.PhotometricInterpretation = "YBR_FULL_422" if rgb else "MONOCHROME2"
        parts = []
        for f in frames:
            buf = io.BytesIO()
            Image.fromarray(f, "RGB" if rgb else "L").save(buf, format="JPEG", quality=95)
            parts.append(buf.getvalue())
        ds.PixelData = encapsulate(parts)
        ds["PixelData"].VR = "OB"
        ds.LossyImageCompression = "01"
    else:
        ds.PhotometricInterpretation = "RGB" if rgb else "MONOCHROME2"
        ds.PixelData = frames.tobytes()
        if encoding == "rle":
            ds.compress(RLELossless, frames if not rgb else frames, encoding_plugin="pydicom")
    ds.save_as(str(path), enforce_file_format=True)
    return path
