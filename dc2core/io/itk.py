"""ITK image files (NIfTI, NRRD, MHA) with exact geometry, through SimpleITK.

A :class:`~dc2core.compounding.Grid` is ITK's image geometry: the file's origin, spacing and
direction are the grid's, written as they are. ITK's physical space is LPS; DC2's world frame *is*
that physical space (world mm = LPS mm), so a reader in RAS (nibabel, Slicer) finds world point
(x, y, z) at (-x, -y, z). Nothing is flipped here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, GeometryError
from ..options import FORMATS
from .outputs import atomic_file

__all__ = ["write_image", "read_image", "image_suffix"]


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
        path: .nii.gz, .nii, .nrrd or .mha (compressed where the format allows).
        overwrite: replace an existing file.

    Returns:
        The path written.
    """
    import SimpleITK as sitk

    a = np.asarray(array)
    if a.shape != grid.shape:
        raise GeometryError(f"array shape {a.shape} does not match the grid's (nz, ny, nx) = {grid.shape}", path=path)
    ext = image_suffix(path)
    img = sitk.GetImageFromArray(np.ascontiguousarray(a))
    img.SetOrigin(tuple(float(v) for v in grid.origin))
    img.SetSpacing(tuple(float(v) for v in grid.spacing))
    img.SetDirection(tuple(float(v) for v in grid.direction.ravel()))  # row-major, columns = axes
    with atomic_file(path, overwrite=overwrite, suffix=ext) as tmp:
        sitk.WriteImage(img, str(tmp), useCompression=ext != ".nii")
    return Path(path)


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
