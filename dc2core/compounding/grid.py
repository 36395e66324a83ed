"""The output grid of a reconstruction and how it is fitted to a sweep.

Convention
----------
A :class:`Grid` is an oriented, regularly spaced box in the world frame (mm):

- ``origin`` (3,) mm: world position of the centre of voxel index (0, 0, 0);
- ``spacing`` (3,) mm: voxel size along the grid's x, y, z axes;
- ``direction`` (3, 3): its *columns* are the grid's x, y, z axes as unit vectors in the world
  (a rotation, det +1);
- ``size`` (nx, ny, nz): voxel counts.

Voxel index (i, j, k) (i along x) sits at ``origin + direction @ (spacing * (i, j, k))``. Arrays
on the grid are stored (nz, ny, nx), as SimpleITK's ``GetArrayFromImage`` returns them, so voxel
(i, j, k) is ``array[k, j, i]``. This is exactly ITK's image geometry, so
:func:`dc2core.io.itk.write_image` writes these four fields as they are.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError, SweepError
from ..field import detect_field
from ..geometry import average_rigid
from ..sweep import check_rigid

__all__ = ["Grid", "grid_for_sweep", "field_outline", "resolve_spacing"]


@dataclass(frozen=True)
class Grid:
    """Oriented voxel grid in the world frame (see the module docstring for the convention)."""

    origin: np.ndarray
    spacing: np.ndarray
    direction: np.ndarray
    size: tuple[int, int, int]

    def __post_init__(self) -> None:
        o = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        s = np.asarray(self.spacing, dtype=np.float64).reshape(-1)
        d = np.asarray(self.direction, dtype=np.float64)
        size = tuple(int(n) for n in np.ravel(self.size))
        if o.shape != (3,) or not np.isfinite(o).all():
            raise GeometryError(f"grid origin must be 3 finite mm values, got {self.origin!r}")
        if s.shape != (3,) or not (np.isfinite(s).all() and (s > 0).all()):
            raise GeometryError(f"grid spacing must be 3 positive mm values, got {self.spacing!r}")
        if d.shape != (3, 3) or not np.isfinite(d).all():
            raise GeometryError(f"grid direction must be a finite 3x3 matrix, got shape {d.shape}")
        if np.abs(d.T @ d - np.eye(3)).max() > 1e-6 or np.linalg.det(d) < 0:
            raise GeometryError("grid direction must be a rotation (orthonormal columns, det +1)")
        if len(size) != 3 or min(size) < 1:
            raise GeometryError(f"grid size must be 3 positive voxel counts (nx, ny, nz), got {self.size!r}")
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "spacing", s)
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "size", size)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (nz, ny, nx)."""
        return self.size[2], self.size[1], self.size[0]

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size, dtype=np.int64))

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing))

    @property
    def index_to_world(self) -> np.ndarray:
        """(4, 4) affine: continuous index (i, j, k, 1) -> world mm."""
        m = np.eye(4)
        m[:3, :3] = self.direction * self.spacing[None, :]
        m[:3, 3] = self.origin
        return m

    def to_world(self, ijk) -> np.ndarray:
        """(..., 3) continuous voxel indices (i, j, k) -> (..., 3) world mm."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return self.origin + (ijk * self.spacing) @ self.direction.T

    def to_index(self, xyz) -> np.ndarray:
        """(..., 3) world mm -> (..., 3) continuous voxel indices (i, j, k)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        return ((xyz - self.origin) @ self.direction) / self.spacing

    def to_dict(self) -> dict:
        """JSON-ready description (mm)."""
        return {"origin_mm": self.origin.tolist(), "spacing_mm": self.spacing.tolist(),
                "direction": self.direction.tolist(), "size": list(self.size)}


def field_outline(field: np.ndarray) -> np.ndarray:
    """(H, W) bool field -> (K, 2) pixel (row, col) of each row's first and last field pixel.

    Their convex hull is the field's, so the bounding box of their images under any affine
    map is the bounding box of the whole field's image.
    """
    rows = np.flatnonzero(field.any(axis=1))
    if rows.size == 0:
        raise SweepError("the imaging field is empty: no pixel would be pasted")
    sub = field[rows]
    first = np.argmax(sub, axis=1)
    last = sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)
    return np.concatenate([np.stack([rows, first], 1), np.stack([rows, last], 1)]).astype(np.float64)


def resolve_spacing(spacing, pixel_spacing) -> np.ndarray:
    """Voxel spacing (3,) mm from ``None`` (isotropic, mean of the pixel spacings sx, sy),
    one number (isotropic) or three numbers (x, y, z)."""
    if spacing is None:
        return np.full(3, float(np.mean(pixel_spacing)))
    s = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if s.size == 1:
        s = np.repeat(s, 3)
    if s.shape != (3,) or not (np.isfinite(s).all() and (s > 0).all()):
        raise GeometryError(f"voxel spacing must be one or three positive mm values, got {spacing!r}")
    return s


def grid_for_sweep(sweep, poses=None, *, spacing=None, oriented: bool = True, field=None,
                   margin_mm: float = 1.0) -> Grid:
    """The grid that just holds every imaging-field pixel of every frame.

    Args:
        sweep: a :class:`dc2core.sweep.Sweep` (frames, pixel spacing, optional field).
        poses: (T, 4, 4) ``frame_to_world`` mm; default ``sweep.poses``.
        spacing: voxel size in mm: ``None`` = isotropic mean(sx, sy), a number, or (x, y, z).
        oriented: True: the grid axes are the mean frame orientation (quaternion mean of the
            poses' rotations: x lateral, y depth, z elevation), a tight box around a sweep;
            False: the world axes.
        field: (H, W) bool imaging field; default ``sweep.field``, else
            :func:`dc2core.field.detect_field`.
        margin_mm: added on every side of the pixel centres' bounding box.

    Returns:
        A :class:`Grid` whose voxel centres cover the box, with voxel (0, 0, 0) at its low corner.
    """
    if poses is None:
        poses = sweep.require_poses(why="fitting a grid")
    path = sweep.meta.get("source")
    poses = check_rigid(poses, what="frame pose", path=path)
    if poses.shape != (sweep.n_frames, 4, 4):
        raise SweepError(f"poses must be ({sweep.n_frames}, 4, 4), got {poses.shape}", path=path)
    if field is None:
        field = sweep.field if sweep.field is not None else detect_field(sweep.frames, path=path)
    sp = resolve_spacing(spacing, sweep.spacing)
    if not (math.isfinite(margin_mm) and margin_mm >= 0):
        raise GeometryError(f"margin_mm must be >= 0, got {margin_mm!r}")
    rc = field_outline(np.asarray(field, dtype=bool))
    sx, sy = sweep.spacing
    local = np.stack([rc[:, 1] * sx, rc[:, 0] * sy, np.zeros(len(rc)), np.ones(len(rc))], 1)  # (K, 4)
    world = (poses[:, :3, :] @ local.T).transpose(0, 2, 1).reshape(-1, 3)  # (T*K, 3); matmul, not einsum
    direction = average_rigid(poses)[:3, :3] if oriented else np.eye(3)
    along = world @ direction  # coordinates along the grid axes
    lo = along.min(axis=0) - margin_mm
    hi = along.max(axis=0) + margin_mm
    size = np.ceil((hi - lo) / sp - 1e-9).astype(np.int64) + 1
    return Grid(origin=direction @ lo, spacing=sp, direction=direction, size=tuple(int(n) for n in size))
