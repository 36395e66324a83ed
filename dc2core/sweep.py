"""The :class:`Sweep`: one freehand ultrasound acquisition.

Conventions (see docs/conventions.md):

- ``frames``: (T, H, W) intensities, row ``i`` is depth, column ``j`` lateral.
- ``spacing``: (sx, sy) mm per pixel along columns (x, lateral) and rows (y, depth).
- Image frame (mm): origin at the centre of pixel (0, 0); pixel (i, j) is at
  (j * sx, i * sy, 0).
- ``poses``: optional (T, 4, 4) ``frame_to_world`` rigid transforms, mm.
- ``masks``: optional (T, H, W) uint8 labelmaps (1 = prostate).
- ``field``: optional (H, W) bool imaging field (the fan); ``None`` = unknown.
- ``timestamps``: optional (T,) seconds.
- ``image_affine``: optional (4, 4) non-rigid residual of the image frame (see below).

Non-rigid calibrations (``image_affine``)
-----------------------------------------
A PLUS / fCal calibration maps image *pixels* to probe mm with an affine that, once the pixel
scale is taken out, is not exactly a rotation (a shear or stretch of a few per cent). ``poses``
stay rigid: they place the rigid, mm image frame. The residual is kept apart, in the image
frame: pixel (i, j) sits at ``image_affine @ (j * sx, i * sy, 0, 1)`` in the image frame, so

    pixel_to_world[t] = poses[t] @ image_affine @ diag(sx, sy, 1, 1)

maps every pixel (col, row, 0, 1) exactly as PLUS's ImageToReference of frame t does (the third,
elevation column is of unit length here; PLUS's carries the calibration's elevation scale,
which no pixel uses). ``image_affine`` is the same for every frame,
has no translation and maps (0, 0, 0) to itself; its 3x3 is symmetric positive definite, the
``P`` of the polar decomposition ``R P`` of the scale-free calibration
(:func:`dc2core.io.calibration.read_calibration`). ``None`` means the identity (a rigid
calibration). Compounding applies it (:func:`dc2core.compounding.compound`); the motion
network works in the rigid image frame and ignores it.
"""
from __future__ import annotations

from dataclasses import dataclass, field as dc_field, replace
from typing import Any

import numpy as np

from .errors import SweepError

#: Tolerance on ``R^T R - I`` for a pose to count as rigid.
RIGID_TOLERANCE = 1e-3


def check_rigid(poses: np.ndarray, *, what: str = "pose", path=None, tol: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate (..., 4, 4) rigid transforms; return them as float64.

    Raises:
        SweepError: naming the first bad index when a transform is not finite,
            not 4x4, has a wrong last row, is sheared/scaled, or is a reflection.
    """
    try:
        poses = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as e:  # ragged lists, strings
        raise SweepError(f"{what}s must be (..., 4, 4) numbers ({e})", path=path) from None
    if poses.shape[-2:] != (4, 4):
        raise SweepError(f"{what}s must have shape (..., 4, 4), got {poses.shape}", path=path)
    flat = poses.reshape(-1, 4, 4)
    bad = ~np.isfinite(flat).all(axis=(1, 2))
    if bad.any():
        raise SweepError(f"{what} {int(np.argmax(bad))} contains NaN or infinity", path=path)
    last = np.abs(flat[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    if (last > 1e-6).any():
        raise SweepError(f"{what} {int(np.argmax(last > 1e-6))} has last row {flat[int(np.argmax(last > 1e-6)), 3]} (expected 0 0 0 1)", path=path)
    rot = flat[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    if (err > tol).any():
        k = int(np.argmax(err > tol))
        raise SweepError(
            f"{what} {k} is not rigid: its rotation part deviates from orthonormal by {err[k]:.3g} "
            f"(tolerance {tol:g}); scale or shear must be taken out first",
            path=path,
        )
    det = np.linalg.det(rot)
    if (det < 0).any():
        raise SweepError(f"{what} {int(np.argmax(det < 0))} is a reflection (det < 0)", path=path)
    return poses


#: Largest stretch of an ``image_affine``: singular values of its 3x3 within 1 +- this.
IMAGE_AFFINE_LIMIT = 0.1


def check_image_affine(affine, *, path=None) -> np.ndarray:
    """Validate a (4, 4) ``image_affine`` (see the module docstring); return it as float64.

    Raises:
        SweepError: wrong shape, not finite, last row not 0 0 0 1, a translation, or a 3x3 whose
            singular values leave 1 +- :data:`IMAGE_AFFINE_LIMIT` or whose determinant is <= 0.
    """
    try:
        a = np.asarray(affine, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SweepError(f"image_affine must be a 4x4 matrix of numbers, got {affine!r:.80}", path=path) from e
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise SweepError(f"image_affine must be a finite (4, 4) matrix, got shape {a.shape}", path=path)
    if np.abs(a[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9 or np.abs(a[:3, 3]).max() > 1e-9:
        raise SweepError("image_affine must keep the image origin: last row 0 0 0 1 and no translation, got "
                         f"{a[:3, 3].tolist()} / {a[3].tolist()}", path=path)
    sv = np.linalg.svd(a[:3, :3], compute_uv=False)
    if np.abs(sv - 1.0).max() > IMAGE_AFFINE_LIMIT or np.linalg.det(a[:3, :3]) <= 0:
        raise SweepError(f"image_affine is too far from rigid (singular values {', '.join(f'{v:.4g}' for v in sv)}, "
                         f"det {np.linalg.det(a[:3, :3]):.4g}); expected a residual within {IMAGE_AFFINE_LIMIT:.0%}",
                         path=path)
    return a


@dataclass(frozen=True)
class Sweep:
    """A validated freehand sweep. Construct it; it checks itself.

    Attributes:
        frames: (T, H, W) uint8 or float32 intensities.
        spacing: (sx, sy) mm per pixel, columns then rows.
        poses: optional (T, 4, 4) float64 ``frame_to_world``, mm.
        masks: optional (T, H, W) labelmaps, kept as uint8 0 / 1: any label > 0 is the gland, and
            float masks with values between 0 and 1 (probabilities) are the gland from 0.5.
        field: optional (H, W) bool imaging field (fan).
        timestamps: optional (T,) float64 seconds.
        name: short case name (used for output folders).
        meta: provenance (source file, format, simulator parameters, ...).
        image_affine: optional (4, 4) float64 non-rigid residual of the image frame, mm
            (module docstring): ``poses[t] @ image_affine @ diag(sx, sy, 1, 1)`` is the pixel ->
            world map. None = identity.
    """

    frames: np.ndarray
    spacing: tuple[float, float]
    poses: np.ndarray | None = None
    masks: np.ndarray | None = None
    field: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    name: str = "sweep"
    meta: dict[str, Any] = dc_field(default_factory=dict)
    image_affine: np.ndarray | None = None

    def __post_init__(self) -> None:
        path = self.meta.get("source")
        frames = np.asarray(self.frames)
        if frames.ndim != 3:
            raise SweepError(f"frames must be (T, H, W), got shape {frames.shape}", path=path)
        if frames.shape[0] < 1 or frames.shape[1] < 2 or frames.shape[2] < 2:
            raise SweepError(f"frames must hold at least 1 frame of 2x2 pixels, got shape {frames.shape}", path=path)
        if frames.dtype.kind not in "uifb":  # strings, objects, complex: not an image's values
            raise SweepError(f"frames must hold real numbers, got {frames.dtype} values", path=path)
        if frames.dtype not in (np.uint8, np.float32):
            frames = frames.astype(np.float32)
        if frames.dtype == np.float32 and not np.isfinite(frames).all():
            raise SweepError("frames contain NaN or infinity", path=path)
        object.__setattr__(self, "frames", frames)
        try:
            sp = tuple(float(s) for s in np.ravel(np.asarray(self.spacing, dtype=object)))
        except (TypeError, ValueError):
            raise SweepError(f"spacing must be two positive finite mm values (sx, sy), got {self.spacing!r}",
                             path=path) from None
        if len(sp) != 2 or not all(np.isfinite(s) and s > 0 for s in sp):
            raise SweepError(f"spacing must be two positive finite mm values (sx, sy), got {self.spacing!r}", path=path)
        object.__setattr__(self, "spacing", sp)
        t, h, w = frames.shape
        if self.poses is not None:
            poses = check_rigid(self.poses, what="frame pose", path=path)
            if poses.shape != (t, 4, 4):
                raise SweepError(f"poses must be ({t}, 4, 4) for {t} frames, got {poses.shape}", path=path)
            object.__setattr__(self, "poses", poses)
        if self.masks is not None:
            masks = np.asarray(self.masks)
            if masks.shape != (t, h, w):
                raise SweepError(f"masks must have the frames' shape {(t, h, w)}, got {masks.shape}", path=path)
            if masks.dtype.kind not in "uifb":
                raise SweepError(f"masks must hold numbers, got {masks.dtype} values", path=path)
            if masks.dtype.kind == "f":
                if not np.isfinite(masks).all():
                    raise SweepError("masks contain NaN or infinity", path=path)
                if ((masks > 0) & (masks < 1)).any():  # probabilities: the gland where more likely than not
                    masks = masks >= 0.5
            object.__setattr__(self, "masks", (masks > 0).astype(np.uint8))
        if self.field is not None:
            fld = np.asarray(self.field, dtype=bool)
            if fld.shape != (h, w):
                raise SweepError(f"field must be ({h}, {w}), got {fld.shape}", path=path)
            object.__setattr__(self, "field", fld)
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, dtype=np.float64)
            if ts.shape != (t,) or not np.isfinite(ts).all():
                raise SweepError(f"timestamps must be {t} finite values, got shape {ts.shape}", path=path)
            object.__setattr__(self, "timestamps", ts)
        if self.image_affine is not None:
            object.__setattr__(self, "image_affine", check_image_affine(self.image_affine, path=path))

    # -- convenience -------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of one frame."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    @property
    def tracked(self) -> bool:
        return self.poses is not None

    def pixel_to_world(self, poses=None) -> np.ndarray:
        """(T, 4, 4) pixel (col, row, 0, 1) -> world mm: ``poses @ image_affine @ diag(sx, sy, 1, 1)``.

        ``poses`` default ``self.poses`` (rigid ``frame_to_world``)."""
        p = self.require_poses(why="pixel_to_world") if poses is None else np.asarray(poses, dtype=np.float64)
        m = p if self.image_affine is None else p @ self.image_affine
        return m @ np.diag([self.spacing[0], self.spacing[1], 1.0, 1.0])

    def require_frames(self, n: int, *, why: str) -> None:
        """Raise SweepError unless the sweep has at least ``n`` frames."""
        if self.n_frames < n:
            raise SweepError(f"{why} needs at least {n} frames, the sweep has {self.n_frames}", path=self.meta.get("source"))

    def require_poses(self, *, why: str) -> np.ndarray:
        if self.poses is None:
            missing = self.meta.get("transforms_missing")  # a Slicer sequence: the file looked for, the candidates
            raise SweepError(f"{why} needs tracked poses, and this sweep has no tracking"
                             + (f": {missing}" if missing else ""), path=self.meta.get("source"))
        return self.poses

    def with_(self, **changes: Any) -> "Sweep":
        """A copy with some fields replaced (validated again)."""
        return replace(self, **changes)

    def subset(self, index) -> "Sweep":
        """Frames selected by a slice or index array (poses/masks/timestamps follow)."""
        sel = lambda a: None if a is None else a[index]  # noqa: E731
        return replace(self, frames=self.frames[index], poses=sel(self.poses), masks=sel(self.masks),
                       timestamps=sel(self.timestamps))
