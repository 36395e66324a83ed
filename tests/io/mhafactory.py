"""Build small MetaImage / PLUS / NRRD files by hand, independently of dc2core's writer."""
from __future__ import annotations

import gzip
import os
import zlib
from pathlib import Path

import numpy as np

#: Real PLUS recordings (PLUS's own test data, BSD licence, unedited copies of the project's
#: shared/data/plus: see tests/data/plus/README.md); DC2_PLUS_DATA points elsewhere.
PLUS_DATA = Path(os.environ.get("DC2_PLUS_DATA", Path(__file__).resolve().parents[1] / "data" / "plus"))

MET = {"uint8": "MET_UCHAR", "int8": "MET_CHAR", "uint16": "MET_USHORT", "int16": "MET_SHORT",
       "float32": "MET_FLOAT", "float64": "MET_DOUBLE", "int32": "MET_INT"}


def mat_str(m) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(m).ravel())


def make_mha(path: Path, frames: np.ndarray, frame_fields=None, *, extra=None, compress=False,
             element_type=None, data: bytes | None = None, dims: str | None = None,
             raw_name: str | None = None, msb=False) -> Path:
    """Write a metafile: header (+ per-frame ``Seq_FrameNNNN_<key>`` from ``frame_fields[k]``) + data."""
    frames = np.asarray(frames)
    t, h, w = frames.shape
    dt = frames.dtype.newbyteorder(">" if msb else "<")
    payload = frames.astype(dt).tobytes() if data is None else data
    if compress and data is None:
        payload = zlib.compress(payload)
    lines = ["ObjectType = Image", "NDims = 3", f"BinaryDataByteOrderMSB = {msb}",
             f"CompressedData = {bool(compress)}"]
    if compress:
        lines.append(f"CompressedDataSize = {len(payload)}")
    lines += [f"DimSize = {dims or f'{w} {h} {t}'}", "ElementSpacing = 1 1 1",
              f"ElementType = {element_type or MET[frames.dtype.name]}"]
    for k, v in (extra or {}).items():
        lines.append(f"{k} = {v}")
    for k, ff in enumerate(frame_fields or []):
        for key, v in ff.items():
            lines.append(f"Seq_Frame{k:04d}_{key} = {v}")
    path = Path(path)
    if raw_name is None:
        lines.append("ElementDataFile = LOCAL")
        path.write_bytes(("\n".join(lines) + "\n").encode() + payload)
    else:
        lines.append(f"ElementDataFile = {raw_name}")
        path.write_text("\n".join(lines) + "\n")
        (path.parent / raw_name).write_bytes(payload)
    return path


def rigid(k: int) -> np.ndarray:
    """A known rigid pose for frame k (rotation about z and x, translation)."""
    a, b = 0.1 * k, 0.05 * k + 0.2
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    m = np.eye(4)
    m[:3, :3] = rz @ rx
    m[:3, 3] = [1.5 * k, -2.0 + k, 0.5 * k * k]
    return m


def frames_uint8(t=4, h=6, w=5, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (t, h, w), dtype=np.uint8)


def plus_fields(poses, spacing, name="ImageToReference", status=None, timestamps=True):
    """Per-frame fields with pixel-scaled ``<name>Transform`` (PLUS convention)."""
    s = np.diag([spacing[0], spacing[1], 1.0, 1.0])
    out = []
    for k, p in enumerate(poses):
        ff = {f"{name}Transform": mat_str(p @ s), f"{name}TransformStatus": (status or {}).get(k, "OK")}
        if timestamps:
            ff["Timestamp"] = str(0.1 * k)
        out.append(ff)
    return out


def make_nrrd(path: Path, data_f: np.ndarray, *, kinds: str, directions: str, space="left-posterior-superior",
              origin="(0,0,0)", extra: str = "") -> Path:
    """Write a gzip NRRD from an array in NRRD (Fortran, fastest-first) axis order."""
    sizes = " ".join(str(s) for s in data_f.shape)
    type_ = {"uint8": "unsigned char", "float32": "float", "uint16": "unsigned short"}[data_f.dtype.name]
    hdr = (f"NRRD0004\ntype: {type_}\ndimension: {data_f.ndim}\nspace: {space}\nsizes: {sizes}\n"
           f"space directions: {directions}\nkinds: {kinds}\nendian: little\nencoding: gzip\n"
           f"space origin: {origin}\n{extra}\n")
    Path(path).write_bytes(hdr.encode() + gzip.compress(np.asfortranarray(data_f).tobytes(order="F")))
    return Path(path)


def make_plus_nrrd(path: Path, frames: np.ndarray, frame_fields=None, *, space3d=False, compress=True,
                   orientation="MF", spacing=(1.0, 1.0), extra: str = "") -> Path:
    """Write a NRRD in PLUS's sequence layout by hand: (T, H, W) frames, per-frame ``Seq_Frame`` key/values.

    2-D space (``kinds: domain domain list``, ``space dimension: 2``) or, with ``space3d``, the 3-D
    one (``domain domain domain list``, sizes W H 1 T); one frame: ``dimension: 2`` without a list axis."""
    frames = np.asarray(frames)
    t, h, w = frames.shape
    type_ = {"uint8": "uint8", "float32": "float", "uint16": "ushort"}[frames.dtype.name]
    sx, sy = spacing
    if t == 1 and not space3d:
        geo = ["dimension: 2", "kinds: domain domain", f"sizes: {w} {h}", "space dimension: 2",
               f"space directions: ({sx},0) (0,{sy})", "space origin: (0,0)"]
    elif space3d:
        geo = ["dimension: 4", "kinds: domain domain domain list", f"sizes: {w} {h} 1 {t}", "space dimension: 3",
               f"space directions: ({sx},0,0) (0,{sy},0) (0,0,1) none", "space origin: (0,0,0)"]
    else:
        geo = ["dimension: 3", "kinds: domain domain                list", f"sizes: {w} {h}   {t}",
               "space dimension: 2", f"space directions: ({sx},0) (0,{sy}) none", "space origin: (0,0)"]
    lines = ["NRRD0004", "# Complete NRRD file format specification at:", "# http://teem.sourceforge.net/nrrd/format.html",
             *geo[:1], f"encoding: {'gz' if compress else 'raw'}", "endian: little", *geo[1:], f"type: {type_}",
             f"ultrasound image orientation:={orientation}", "ultrasound image type:=BRIGHTNESS"]
    for k, ff in enumerate(frame_fields or []):
        for key, v in ff.items():
            lines.append(f"Seq_Frame{k:04d}_{key}:={v}")
    if extra:
        lines.append(extra)
    data = frames.astype(frames.dtype.newbyteorder("<")).tobytes()
    if compress:
        data = gzip.compress(data)
    Path(path).write_bytes(("\n".join(lines) + "\n\n").encode() + data)
    return Path(path)


def device_set_xml(path: Path, image_to_probe, *, others=(), volume_reconstruction: str = "") -> Path:
    """A minimal PLUS device set: CoordinateDefinitions with Image->Probe (None: without) + others
    (from, to, 4x4)."""
    def tr(f, t, m):
        rows = "\n        ".join(" ".join(repr(float(v)) for v in r) for r in np.asarray(m))
        return f'    <Transform From="{f}" To="{t}"\n      Matrix="\n        {rows}"\n      Error="0.5" />'
    first = [] if image_to_probe is None else [tr("Image", "Probe", image_to_probe)]
    body = "\n".join(first + [tr(f, t, m) for f, t, m in others])
    Path(path).write_text(f'<PlusConfiguration version="2.0">\n  <CoordinateDefinitions>\n{body}\n'
                          f'  </CoordinateDefinitions>\n  {volume_reconstruction}\n</PlusConfiguration>\n')
    return Path(path)


def sheared_calibration(spacing=(0.08, 0.075), shear=0.02, stretch=0.01) -> np.ndarray:
    """A non-rigid pixel -> probe calibration like fCal's: rotation @ (shear, stretch) @ pixel scale."""
    a = 0.4
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    rx = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    nonrigid = np.array([[1 + stretch, shear, 0], [0, 1 - stretch, 0], [0, 0, 1.0]])
    m = np.eye(4)
    m[:3, :3] = rot @ rx @ nonrigid @ np.diag([spacing[0], spacing[1], spacing[0]])
    m[:3, 3] = [12.0, -40.0, 7.5]
    return m
