"""Build small MetaImage / PLUS / NRRD files by hand, independently of dc2core's writer."""
from __future__ import annotations

import gzip
import zlib
from pathlib import Path

import numpy as np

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
