"""ITK image files (NIfTI, NRRD, MHA) with exact geometry, through SimpleITK.

A :class:`~dc2core.compounding.Grid` is ITK's image geometry: the file's origin, spacing and
direction are the grid's, written as they are. ITK's physical space is LPS; DC2's world frame *is*
that physical space (world mm = LPS mm), so a reader in RAS (nibabel, Slicer) finds world point
(x, y, z) at (-x, -y, z). Nothing is flipped here.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, GeometryError
from ..options import FORMATS
from .outputs import atomic_file

__all__ = ["write_image", "read_image", "image_suffix", "gzip_file"]


def image_suffix(path: str | Path) -> str:
    """The format extension of ``path`` ('.nii.gz', '.nii', '.nrrd' or '.mha': :data:`dc2core.options.FORMATS`)."""
    name = Path(path).name.lower()
    for fmt in FORMATS:  # "nii.gz" is tried before "nii"
        if name.endswith("." + fmt):
            return "." + fmt
    raise FileFormatError(f"unknown image format; expected a name ending in "
                          f"{', '.join('.' + f for f in FORMATS)}", path=path)


def write_image(array: np.ndarray, grid, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write an (nz, ny, nx) array on ``grid`` to ``path`` (format from the extension), atomically.

    Args:
        array: (nz, ny, nx) uint8, float32 (or anything SimpleITK takes); ``array[k, j, i]`` is
            voxel (i, j, k).
        grid: its :class:`~dc2core.compounding.Grid` (origin, spacing mm; direction columns = axes).
        path: .nii.gz, .nii, .nrrd or .mha (compressed where the format allows; .nii.gz at gzip
            level :data:`GZIP_LEVEL`).
        overwrite: replace an existing file.

    Returns:
        The path written.
    """
    import SimpleITK as sitk

    a = np.asarray(array)
    if a.shape != grid.shape:
        raise GeometryError(f"array shape {a.shape} does not match the grid's (nz, ny, nx) = {grid.shape}", path=path)
    ext = image_suffix(path)
    a = np.ascontiguousarray(a)

    def image(arr):
        img = sitk.GetImageFromArray(arr)
        img.SetOrigin(tuple(float(v) for v in grid.origin))
        img.SetSpacing(tuple(float(v) for v in grid.spacing))
        img.SetDirection(tuple(float(v) for v in grid.direction.ravel()))  # row-major, columns = axes
        return img

    with atomic_file(path, overwrite=overwrite, suffix=ext) as tmp:
        if ext == ".nii.gz":  # SimpleITK's NIfTI bytes, gzipped here at level 1 (ITK's own gzip: level 6)
            raw = tmp.with_name(tmp.name[:-3])
            try:
                header = _nifti_header(a, image, raw)
                if header is not None:  # the header of SimpleITK's .nii, then the array's bytes
                    gzip_pieces([header, a], tmp)
                else:
                    sitk.WriteImage(image(a), str(raw), useCompression=False)
                    gzip_pieces([raw], tmp)
            finally:
                raw.unlink(missing_ok=True)
        else:
            sitk.WriteImage(image(a), str(tmp), useCompression=ext != ".nii")
    return Path(path)


def _nifti_header(a: np.ndarray, image, scratch: Path) -> bytes | None:
    """The header SimpleITK writes for ``a``'s .nii, taken from its .nii of ``a``'s first slice
    (the geometry is the same; only ``dim[3]`` differs, patched here), so the full volume's
    .nii is never written only to be read back. None where the slice's file is not the NIfTI-1
    layout expected (header, then exactly the slice's bytes): the caller writes it whole."""
    import SimpleITK as sitk

    nz, ny, nx = a.shape
    if not 1 <= nz <= 32767 or a.dtype.byteorder == ">":
        return None
    sitk.WriteImage(image(a[:1]), str(scratch), useCompression=False)
    data = scratch.read_bytes()
    scratch.unlink()
    head = data[:348]
    if len(head) < 348 or np.frombuffer(head, "<i4", 1, 0)[0] != 348 or head[344:348] != b"n+1\x00":
        return None
    offset = int(np.frombuffer(head, "<f4", 1, 108)[0])
    dims = np.frombuffer(head, "<i2", 4, 40)
    if offset < 348 or len(data) != offset + a[:1].nbytes or tuple(dims) != (3, nx, ny, 1):
        return None
    header = bytearray(data[:offset])
    header[46:48] = np.int16(nz).astype("<i2").tobytes()
    return bytes(header)


#: gzip level of the written .nii.gz: level 1 is 2-3x faster than zlib's default 6 and, on
#: reconstructed volumes (half empty, float32), within 10 % of its size.
GZIP_LEVEL = 1
_PIECE = 16 << 20


def _compress_function(level: int):
    """bytes -> one complete gzip member: ISA-L's (package ``isal``, ~8x faster) when installed,
    else zlib's; both run outside the GIL."""
    try:
        from isal import isal_zlib

        lvl = min(level, isal_zlib.ISAL_BEST_COMPRESSION)
        return lambda data: isal_zlib.compress(data, lvl, 31)
    except ImportError:
        import zlib

        return lambda data: zlib.compress(data, level, 31)


def _pieces(parts):
    """memoryviews of at most 16 MiB over ``parts`` (bytes, arrays, file paths), in order."""
    for part in parts:
        if isinstance(part, (str, Path)):
            with open(part, "rb") as f:
                while piece := f.read(_PIECE):
                    yield memoryview(piece)
            continue
        view = memoryview(np.ascontiguousarray(part)).cast("B") if isinstance(part, np.ndarray) else memoryview(part)
        for start in range(0, len(view), _PIECE):
            yield view[start:start + _PIECE]


def gzip_pieces(parts, dst: str | Path, *, level: int = GZIP_LEVEL, threads: int | None = None) -> None:
    """Write ``dst`` as the gzip of ``parts`` in order (bytes, arrays: their C-order bytes, or
    file paths): 16 MiB pieces, each compressed as its own gzip member, ``threads`` at a time
    (default: up to two, the cores of the machine this runs on). A gzip file of several members
    decompresses to their concatenation (RFC 1952); zlib's gzread (ITK, Slicer), Python's gzip
    and nibabel read it."""
    from concurrent.futures import ThreadPoolExecutor

    compress = _compress_function(level)
    n = threads or min(2, os.cpu_count() or 1)
    with open(dst, "wb") as out:
        if n <= 1:
            for piece in _pieces(parts):
                out.write(compress(piece))
            return
        with ThreadPoolExecutor(max_workers=n, thread_name_prefix="dc2-gzip") as pool:
            window = []  # at most 2 n pieces in flight: memory stays bounded
            for piece in _pieces(parts):
                window.append(pool.submit(compress, piece))
                if len(window) >= 2 * n:
                    out.write(window.pop(0).result())
            for f in window:
                out.write(f.result())


def gzip_file(src: str | Path, dst: str | Path, *, level: int = GZIP_LEVEL, threads: int | None = None) -> None:
    """Write ``dst`` as the gzip of ``src`` (see :func:`gzip_pieces`)."""
    gzip_pieces([src], dst, level=level, threads=threads)


def read_image(path: str | Path):
    """Read an ITK image -> (array (nz, ny, nx), Grid)."""
    import SimpleITK as sitk

    from ..compounding import Grid

    p = Path(path)
    if not p.is_file():
        raise FileFormatError("no such image file", path=p)
    try:
        img = sitk.ReadImage(str(p))
    except RuntimeError as e:
        raise FileFormatError(f"SimpleITK cannot read it: {str(e).strip().splitlines()[-1]}", path=p) from e
    if img.GetDimension() != 3:
        raise FileFormatError(f"expected a 3D image, found {img.GetDimension()}D", path=p)
    d = np.array(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    grid = Grid(origin=np.array(img.GetOrigin()), spacing=np.array(img.GetSpacing()), direction=d,
                size=img.GetSize())
    return sitk.GetArrayFromImage(img), grid
