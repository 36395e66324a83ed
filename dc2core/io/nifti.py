"""A stack of B-mode frames saved as NIfTI (``.nii`` / ``.nii.gz``), untracked.

Python and ITK pipelines often save a sweep's frames as one 3-D image: DC2 reads it as the
metafile reader reads the same image as ``.mha``: the slices (the third axis) are the frames,
the first two voxel sizes the pixel size; a 4-D image of shape (x, y, 1, t) is read the same
way. There is no tracking in it (a ``poses_csv=`` can give it). A pixel size of 1 x 1 mm (a
writer's default) or one that makes the imaging depth implausible is flagged as a placeholder,
as a PLUS file's is: metric commands then refuse it unless ``spacing=`` or a calibration gives it.
"""
from __future__ import annotations

import gzip
import struct
import zlib
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..sweep import Sweep
from ._common import case_name, check_spacing

__all__ = ["NIFTI_SUFFIXES", "read_nifti_sweep"]

NIFTI_SUFFIXES = (".nii.gz", ".nii")
#: The most a gzip stream expands (as :data:`dc2core.io.metafile.ZLIB_MAX_RATIO`): a header that
#: declares more voxels than its file can hold is refused before anything is allocated.
GZIP_MAX_RATIO = 1100


def _declared(head: bytes, p: Path) -> tuple[int, int]:
    """(vox_offset, data bytes) a NIfTI-1 or NIfTI-2 header declares (either byte order)."""
    for order in "<>":
        if len(head) >= 348 and struct.unpack(order + "i", head[:4])[0] == 348:
            dims = struct.unpack(order + "8h", head[40:56])
            bitpix = struct.unpack(order + "h", head[72:74])[0]
            offset = int(struct.unpack(order + "f", head[108:112])[0])
            break
        if len(head) >= 540 and struct.unpack(order + "i", head[:4])[0] == 540:
            dims = struct.unpack(order + "8q", head[16:80])
            bitpix = struct.unpack(order + "h", head[14:16])[0]
            offset = int(struct.unpack(order + "q", head[168:176])[0])
            break
    else:
        raise FileFormatError("not a NIfTI file (its header size is neither 348 nor 540)", path=p)
    n = int(dims[0])
    if not 1 <= n <= 7 or any(d < 0 for d in dims[1:n + 1]) or bitpix <= 0 or bitpix % 8:
        raise FileFormatError(f"NIfTI header declares dim {list(dims[:n + 1]) if 0 <= n <= 7 else dims[0]} and "
                              f"{bitpix} bits per voxel: not an image", path=p)
    return max(offset, 348), int(np.prod([int(d) for d in dims[1:n + 1]], dtype=np.int64)) * (bitpix // 8)


def _gzip_trailer_size(p: Path) -> int:
    """The last 4 bytes of a gzip file: its uncompressed length mod 2**32 (RFC 1952 ISIZE) when whole."""
    with open(p, "rb") as fh:
        fh.seek(-4, 2)
        return struct.unpack("<I", fh.read(4))[0]


def _check_data(p: Path) -> None:
    """Refuse a NIfTI whose data is shorter than its header declares (an interrupted copy: ITK would
    fill the rest with zeros and say nothing) or that declares more than its file can hold."""
    gz = p.name.lower().endswith(".gz")
    try:
        if not gz:
            with open(p, "rb") as fh:
                head = fh.read(540)
            offset, need = _declared(head, p)
            have = p.stat().st_size - offset
        else:
            with gzip.open(p, "rb") as fh:
                head = fh.read(540)
                offset, need = _declared(head, p)
                if offset + need > GZIP_MAX_RATIO * p.stat().st_size + 4096:
                    raise FileFormatError(f"NIfTI header declares {need} bytes of data, more than a "
                                          f"{p.stat().st_size}-byte gzip file can hold", path=p)
                if _gzip_trailer_size(p) == (offset + need) % 2**32:
                    return  # a whole stream ends with its length (ISIZE): ITK decompresses it once, not twice
                fh.seek(0)
                have, left = -offset, offset + need
                while left > 0:  # decompress as far as the data reaches, nothing kept
                    chunk = fh.read(min(left, 1 << 22))
                    if not chunk:
                        break
                    have += len(chunk)
                    left -= len(chunk)
    except (OSError, EOFError, zlib.error) as e:
        if isinstance(e, FileNotFoundError):
            raise FileFormatError("file not found", path=p) from e
        raise FileFormatError(f"cannot read NIfTI: the gzip stream is damaged or cut short ({e})", path=p) from e
    if have < need:
        raise FileFormatError(f"NIfTI header declares {need} bytes of data, the file holds only {max(have, 0)} "
                              "(truncated?)", path=p)


def read_nifti_sweep(path, *, spacing=None) -> Sweep:
    """Read a NIfTI frame stack into an untracked :class:`Sweep` (module docstring)."""
    import SimpleITK as sitk

    from .plus import is_placeholder_spacing

    p = Path(path)
    _check_data(p)
    try:
        img = sitk.ReadImage(str(p))
    except RuntimeError as e:
        first = str(e).strip().splitlines()[-1] if str(e).strip() else "unreadable"
        raise FileFormatError(f"cannot read NIfTI: {first}", path=p) from e
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise FileFormatError(f"expected grey frames, the NIfTI has {img.GetNumberOfComponentsPerPixel()} "
                              "components per voxel", path=p)
    size, vox = img.GetSize(), img.GetSpacing()
    arr = sitk.GetArrayFromImage(img)  # a copy, (t, [1,] y, x): a view would outlive the image
    if img.GetDimension() == 4 and size[2] == 1:
        arr = arr[:, 0]
    elif img.GetDimension() != 3:
        raise FileFormatError(f"expected a 3-D stack of frames (x, y, t) or (x, y, 1, t), got size {list(size)}", path=p)
    frames = np.ascontiguousarray(arr if arr.dtype == np.uint8 else arr.astype(np.float32))
    if not np.isfinite(frames).all():
        raise FileFormatError("frames contain NaN or infinite values", path=p)
    if spacing is not None:
        sp, source = check_spacing(spacing, path=p), "spacing="
    else:
        sp, source = check_spacing((float(vox[0]), float(vox[1])), path=p), "the NIfTI header (pixdim)"
    placeholder = source != "spacing=" and is_placeholder_spacing(sp, frames.shape[1])
    meta = {"source": str(p), "format": "nifti", "n_frames_in_file": int(frames.shape[0]), "dropped_frames": [],
            "spacing_source": source, "spacing_placeholder": bool(placeholder)}
    if placeholder:
        meta["notes"] = [f"pixel spacing {sp[0]:g} x {sp[1]:g} mm from {source} looks like a placeholder "
                         f"(imaging depth {frames.shape[1] * sp[1]:.4g} mm)"]
    return Sweep(frames=frames, spacing=sp, name=case_name(p), meta=meta)
