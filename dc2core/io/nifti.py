"""A stack of B-mode frames saved as NIfTI (``.nii`` / ``.nii.gz``), untracked.

Python and ITK pipelines often save a sweep's frames as one 3-D image: DC2 reads it as the
metafile reader reads the same image as ``.mha``: the slices (the third axis) are the frames,
the first two voxel sizes the pixel size; a 4-D image of shape (x, y, 1, t) is read the same
way. There is no tracking in it (a ``poses_csv=`` can give it). A pixel size of 1 x 1 mm (a
writer's default) or one that makes the imaging depth implausible is flagged as a placeholder,
as a PLUS file's is: metric commands then refuse it unless ``spacing=`` or a calibration gives it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..sweep import Sweep
from ._common import case_name, check_spacing

__all__ = ["NIFTI_SUFFIXES", "read_nifti_sweep"]

NIFTI_SUFFIXES = (".nii.gz", ".nii")


def read_nifti_sweep(path, *, spacing=None) -> Sweep:
    """Read a NIfTI frame stack into an untracked :class:`Sweep` (module docstring)."""
    import SimpleITK as sitk

    from .plus import is_placeholder_spacing

    p = Path(path)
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
