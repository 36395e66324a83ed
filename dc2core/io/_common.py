"""Helpers shared by the readers: names, image folders, transform checks.

Nothing here is public API; the readers use it so that every format reports a
broken input the same way (a :class:`~dc2core.errors.FileFormatError` or
:class:`~dc2core.errors.SweepError` naming the file).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FileFormatError, SweepError

#: Multi-part extensions stripped from a file name to make a case name (longest first).
KNOWN_SUFFIXES = (".seq.mrb", ".mrb", ".mrml", ".igs.mha", ".seq.mha", ".igs.mhd", ".seq.mhd", ".igs.nrrd", ".seq.nrrd", ".igs.nhdr", ".seq.nhdr",
                  ".mha", ".mhd", ".nrrd", ".nhdr",
                  ".nii.gz", ".nii", ".h5", ".hdf5", ".dcm", ".dicom", ".mp4", ".avi", ".mov", ".mkv", ".m4v", ".png")

#: Image files accepted in a frame folder.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

#: Largest pose scale mismatch between frames (relative) before we refuse the file.
SCALE_TOLERANCE = 1e-3


def case_name(path: str | Path) -> str:
    """File name without its (possibly double) extension: ``a/case01.igs.mha`` -> ``case01``."""
    p = Path(path)
    name = p.name
    low = name.lower()
    for sfx in KNOWN_SUFFIXES:
        if low.endswith(sfx) and len(name) > len(sfx):
            return name[: -len(sfx)]
    return p.stem or name


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2.png`` before ``frame10.png``, and frames named by their time
    in seconds, with any number of decimals (``1700000000.05.png`` before ``1700000000.1.png``), in
    time order: a number with a decimal part is compared as that number (then as written, so that
    ``x.1`` and ``x.10``, equal numbers, keep one order)."""
    return [t.lower() if k % 2 == 0 else ((float(t) if "." in t else int(t)), t)
            for k, t in enumerate(re.split(r"(\d+(?:\.\d+)?)", name))]


def image_files(folder: Path) -> list[Path]:
    """Image files of ``folder``, sorted naturally (hidden files ignored)."""
    files = [f for f in folder.iterdir()
             if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda f: natural_key(f.name))


def to_gray(img: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) image -> (H, W) uint8 (8-bit input) or float32 (anything else).

    Colour uses the ITU-R BT.601 luma weights; channel order does not matter much for
    the grey ultrasound frames this is meant for, it is taken as R, G, B(, A).
    """
    a = np.asarray(img)
    if a.ndim == 3:
        if a.shape[2] == 1:
            a = a[..., 0]
        else:
            w = np.array([0.299, 0.587, 0.114])
            g = a[..., :3].astype(np.float64) @ w
            a = np.clip(np.rint(g), 0, 255).astype(np.uint8) if a.dtype == np.uint8 else g.astype(np.float32)
    if a.dtype != np.uint8:
        a = a.astype(np.float32)
    return a


#: The most frames a video or an image folder may decode to (bytes, grey): past it the reader stops.
MAX_DECODED_BYTES = 8 << 30


def read_image_folder(folder: Path, *, what: str = "frame") -> np.ndarray:
    """Read every image of a folder as one (T, H, W) stack (uint8, or float32 for 16-bit images);
    past :data:`MAX_DECODED_BYTES` of frames a ``ResourceError``, as for a video."""
    import cv2

    from ..errors import ResourceError

    files = image_files(folder)
    if not files:
        raise FileFormatError(f"folder holds no {what} images ({', '.join(IMAGE_SUFFIXES)})", path=folder)
    out, total = [], 0
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FileFormatError(f"cannot decode {what} image", path=f)
        if img.ndim == 3 and img.shape[2] >= 3:  # OpenCV gives BGR(A)
            img = img[..., [2, 1, 0]]
        if out and img.dtype != depth:  # one scale for the stack: 8-bit frames among 16-bit ones would go dark
            raise FileFormatError(f"{what} image is {img.dtype} ({img.dtype.itemsize * 8}-bit), the first one "
                                  f"({files[0].name}) is {depth} ({depth.itemsize * 8}-bit): a sweep's images "
                                  "must have one bit depth", path=f)
        depth = img.dtype
        img = to_gray(img)
        if out and img.shape != out[0].shape:
            raise FileFormatError(f"{what} image is {img.shape[1]}x{img.shape[0]} pixels, the first one "
                                  f"({files[0].name}) is {out[0].shape[1]}x{out[0].shape[0]}", path=f)
        total += img.nbytes
        if total > MAX_DECODED_BYTES:
            raise ResourceError(f"the folder's {len(files)} images decode to more than {MAX_DECODED_BYTES >> 30} GiB "
                                "of frames", path=folder)
        out.append(img)
    stack = np.stack(out)
    return stack if stack.dtype == np.uint8 else stack.astype(np.float32)


def parse_numbers(text: str, n: int, *, what: str, path) -> np.ndarray:
    """Parse exactly ``n`` whitespace-separated numbers (float64)."""
    parts = text.split()
    if len(parts) != n:
        raise FileFormatError(f"{what} has {len(parts)} numbers, expected {n}", path=path)
    try:
        return np.array([float(p) for p in parts])
    except ValueError as e:
        raise FileFormatError(f"{what} is not numeric: {text[:80]!r}", path=path) from e


def check_matrices(mats: np.ndarray, labels: Sequence[str], *, path, rigid: bool) -> None:
    """Check (N, 4, 4) transforms: finite, last row 0 0 0 1 and, if ``rigid``, orthonormal, det +1.

    ``labels[k]`` names matrix k in the message (e.g. ``Seq_Frame0003_ImageToReferenceTransform``).
    """
    finite = np.isfinite(mats).all(axis=(1, 2))
    if not finite.all():
        k = int(np.argmin(finite))
        raise SweepError(f"{labels[k]} contains NaN or infinity", path=path)
    last = np.abs(mats[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    if (last > 1e-6).any():
        k = int(np.argmax(last > 1e-6))
        raise SweepError(f"{labels[k]} has last row {mats[k, 3].tolist()}, expected 0 0 0 1", path=path)
    if rigid:
        rot = mats[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
        if (err > 1e-3).any():
            k = int(np.argmax(err > 1e-3))
            raise SweepError(f"{labels[k]} is not rigid (sheared or scaled: rotation part deviates from "
                             f"orthonormal by {err[k]:.3g})", path=path)
        det = np.linalg.det(rot)
        if (det < 0).any():
            k = int(np.argmax(det < 0))
            raise SweepError(f"{labels[k]} is a reflection (det < 0)", path=path)


#: Largest stretch the scale-free part of a pixel-to-mm affine may have: its singular values must
#: lie within 1 +- this (fCal calibrations are within a few per cent; more is not a calibration).
NON_RIGID_LIMIT = 0.1
#: Largest deviation of the scale-free part from a rotation that is taken as number rounding
#: (PLUS writes 6 significant digits): below it no ``image_affine`` is kept.
RIGID_ROUNDING = 1e-5
#: Largest difference of the non-rigid residual between frames (a calibration's is constant).
RESIDUAL_TOLERANCE = 2e-4


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class PixelAffineSplit:
    """A pixel -> mm affine split as ``A = pose @ image_affine @ diag(sx, sy, 1, 1)`` (see
    :func:`split_pixel_affine`).

    Attributes:
        poses: (N, 4, 4) rigid ``frame_to_x``, the image frame in mm.
        spacing: (sx, sy) mm per pixel (median column norms).
        image_affine: (4, 4) non-rigid residual (symmetric 3x3, no translation), or None when
            the scale-free part is a rotation within :data:`RIGID_ROUNDING`.
        singular_values: (3,) of the scale-free 3x3 (frame 0), descending.
        elevation_flipped: the third column was negated to make the frame right-handed.
    """

    poses: np.ndarray
    spacing: tuple[float, float]
    image_affine: np.ndarray | None
    singular_values: np.ndarray
    elevation_flipped: bool


def split_pixel_affine(pixel_to_x: np.ndarray, labels: Sequence[str], *, path) -> PixelAffineSplit:
    """Take the pixel scale and the non-rigid residual out of (N, 4, 4) pixel -> mm transforms.

    Convention (PLUS): ``A`` maps image pixels (col, row, 0, 1) to mm. Column norms of its 3x3
    ``L`` give (sx, sy) (and an elevation scale, dropped); ``L_u = L diag(1/|l_i|)`` is the
    scale-free part. An all-zero third column (a 2-D image) becomes ``l_0 x l_1``; when
    ``det L_u < 0`` the third column is negated (pixels have z = 0, so no pixel moves). The polar
    decomposition ``L_u = R P`` (SVD ``L_u = U S V^T``: ``R = U V^T``, ``P = V S V^T``) gives the
    rigid pose ``[R | t]`` and the residual ``image_affine = [P | 0]``, so that
    ``pose @ image_affine @ diag(sx, sy, 1, 1)`` maps pixels exactly as ``A`` does.

    Raises:
        SweepError: non-finite, zero scale, scale varying between frames (0.1 %), singular
            values outside 1 +- :data:`NON_RIGID_LIMIT`, or a residual that changes between frames.
    """
    m = np.asarray(pixel_to_x, dtype=np.float64)
    check_matrices(m, labels, path=path, rigid=False)
    norms = np.linalg.norm(m[:, :3, :3], axis=1)  # (N, 3): norm of each column
    if (norms[:, :2] <= 1e-12).any():
        k = int(np.argmax((norms[:, :2] <= 1e-12).any(axis=1)))
        raise SweepError(f"{labels[k]} has a zero column: no pixel scale", path=path)
    sx, sy = float(np.median(norms[:, 0])), float(np.median(norms[:, 1]))
    dev = np.maximum(np.abs(norms[:, 0] / sx - 1), np.abs(norms[:, 1] / sy - 1))
    if (dev > SCALE_TOLERANCE).any():
        k = int(np.argmax(dev > SCALE_TOLERANCE))
        raise SweepError(f"{labels[k]} has pixel scale ({norms[k, 0]:.6g}, {norms[k, 1]:.6g}) mm, the sweep's "
                         f"median is ({sx:.6g}, {sy:.6g}): the spacing must not change within a sweep", path=path)
    unit = m.copy()
    unit[:, :3, 0] /= norms[:, :1]
    unit[:, :3, 1] /= norms[:, 1:2]
    z = np.cross(unit[:, :3, 0], unit[:, :3, 1])
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    zn = norms[:, 2:3]
    unit[:, :3, 2] = np.where(zn > 1e-12, m[:, :3, 2] / np.maximum(zn, 1e-12), z)
    flip = np.linalg.det(unit[:, :3, :3]) < 0
    unit[flip, :3, 2] *= -1.0
    u, s, vt = np.linalg.svd(unit[:, :3, :3])
    bad = np.abs(s - 1.0).max(axis=1) > NON_RIGID_LIMIT
    if bad.any():
        k = int(np.argmax(bad))
        raise SweepError(f"{labels[k]} is not rigid: with the pixel scale taken out its singular values are "
                         f"{', '.join(f'{v:.4g}' for v in s[k])} (sheared or stretched by more than "
                         f"{NON_RIGID_LIMIT:.0%}; a calibration's residual is a few per cent at most)", path=path)
    resid = np.einsum("nji,nj,njk->nik", vt, s, vt)  # P = V S V^T
    spread = np.abs(resid - np.median(resid, axis=0)).max(axis=(1, 2))
    if (spread > RESIDUAL_TOLERANCE).any():
        k = int(np.argmax(spread > RESIDUAL_TOLERANCE))
        raise SweepError(f"{labels[k]} is not rigid like the other frames: its shear/stretch differs from theirs by "
                         f"{spread[k]:.3g} (tolerance {RESIDUAL_TOLERANCE:g}); a calibration's is the same in "
                         "every frame", path=path)
    residual = None
    if np.abs(resid - np.eye(3)).max() > RIGID_ROUNDING:
        residual = np.eye(4)
        residual[:3, :3] = resid.mean(axis=0)
    poses = unit.copy()
    if residual is None:
        poses[:, :3, :3] = u @ vt  # the nearest rotation; equal to the columns within rounding
    else:
        poses = unit @ np.linalg.inv(residual)
    check_matrices(poses, labels, path=path, rigid=True)
    return PixelAffineSplit(poses=poses, spacing=(sx, sy), image_affine=residual, singular_values=s[0],
                            elevation_flipped=bool(flip.any()))


def check_spacing(spacing, *, path=None) -> tuple[float, float]:
    """A caller's spacing (sx, sy) mm, validated."""
    try:
        sp = tuple(float(s) for s in np.ravel(spacing))
    except (TypeError, ValueError) as e:
        raise SweepError(f"spacing must be two numbers (sx, sy) mm, got {spacing!r}", path=path) from e
    if len(sp) != 2 or not all(np.isfinite(s) and s > 0 for s in sp):
        raise SweepError(f"spacing must be two positive finite mm values (sx, sy), got {spacing!r}", path=path)
    return sp  # type: ignore[return-value]
