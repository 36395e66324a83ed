"""Read a ``dc2`` output folder back and place it in Slicer's RAS space.

DC2 writes ITK images, whose physical space is LPS: world coordinates in mm,
``x`` towards the patient's left, ``y`` posterior. Slicer's world is RAS. With
``F = diag(-1, -1, 1)``:

- a point: ``p_RAS = F @ p_LPS``;
- an image: ``IJKToRAS = diag(-1, -1, 1, 1) @ [direction * spacing | origin]``
  (ITK index ``(i, j, k)`` is numpy index ``[k, j, i]``);
- a transform (e.g. a ``frame_to_world`` from ``trajectory.csv``):
  ``T_RAS = F4 @ T_LPS @ F4`` with ``F4 = diag(-1, -1, 1, 1)``.

``slicer.util.loadVolume`` applies the image rule itself; :func:`ijk_to_ras`
is what the loaded node must then hold (checked by the tests and by
``SlicerDC2Test``). The trajectory has no Slicer reader, so its RAS form comes
from :func:`poses_lps_to_ras`.

Needs numpy; :func:`read_geometry` needs SimpleITK (bundled with Slicer).
"""
from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: LPS <-> RAS flip for 4x4 transforms (its own inverse).
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

VOLUME_FILE = "volume.nii.gz"
SEGMENTATION_FILE = "segmentation.nii.gz"
TRAJECTORY_FILE = "trajectory.csv"
REPORT_FILE = "report.json"


@dataclass(frozen=True)
class ImageGeometry:
    """ITK geometry: ``size`` (nx, ny, nz) voxels, ``spacing`` (3,) mm, ``origin`` (3,) LPS mm,
    ``direction`` (3, 3) with the axis directions as columns."""

    size: tuple[int, int, int]
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray

    def same_grid(self, other: "ImageGeometry", *, atol: float = 1e-4) -> bool:
        """Same size, and spacing/origin/direction equal within ``atol`` (mm)."""
        return (tuple(self.size) == tuple(other.size) and np.allclose(self.spacing, other.spacing, atol=atol)
                and np.allclose(self.origin, other.origin, atol=atol)
                and np.allclose(self.direction, other.direction, atol=atol))


def read_geometry(path: str | Path) -> ImageGeometry:
    """Header-only read of an image's geometry with SimpleITK."""
    import SimpleITK as sitk

    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as e:
        raise ValueError(f"{path}: cannot read the image header: {e}") from e
    dim = reader.GetDimension()
    if dim != 3:
        raise ValueError(f"{path}: expected a 3D image, found {dim} dimensions")
    return ImageGeometry(size=tuple(int(s) for s in reader.GetSize()),
                         spacing=np.array(reader.GetSpacing(), dtype=float),
                         origin=np.array(reader.GetOrigin(), dtype=float),
                         direction=np.array(reader.GetDirection(), dtype=float).reshape(3, 3))


def ijk_to_lps(geom: ImageGeometry) -> np.ndarray:
    """(4, 4) voxel index (i, j, k) -> LPS mm: ``[direction * spacing | origin]``."""
    m = np.eye(4)
    m[:3, :3] = geom.direction * geom.spacing[None, :]
    m[:3, 3] = geom.origin
    return m


def ijk_to_ras(geom: ImageGeometry) -> np.ndarray:
    """(4, 4) voxel index -> RAS mm: what a Slicer volume node's IJKToRASMatrix holds."""
    return LPS_TO_RAS @ ijk_to_lps(geom)


def poses_lps_to_ras(poses) -> np.ndarray:
    """(*, 4, 4) ``frame_to_world`` in LPS -> the same transforms in RAS (``F @ T @ F``)."""
    poses = np.asarray(poses, dtype=float)
    if poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses must have shape (..., 4, 4), got {poses.shape}")
    return LPS_TO_RAS @ poses @ LPS_TO_RAS


_MATRIX_COL = re.compile(r"(?:^m|_)_?([0-3])_?([0-3])$")


def read_trajectory_csv(path: str | Path) -> np.ndarray:
    """``trajectory.csv`` -> (T, 4, 4) ``frame_to_world`` poses, LPS mm.

    Accepts a header naming the matrix elements by row and column
    (``m00 .. m33``, ``m_0_0``, ``frame_to_world_00`` ...; the last row may be
    omitted, i.e. 12 elements), or 6-DOF columns ``tx, ty, tz, ax, ay, az``
    (mm, degrees, ``R = Rz(az) Ry(ay) Rx(ax)``, via ``dc2core.geometry``). Other
    columns (``frame``, ``time``) are ignored.
    """
    path = Path(path)
    with open(path, newline="") as f:
        rows = list(csv.reader(row for row in f if not row.lstrip().startswith("#")))
    if len(rows) < 2:
        raise ValueError(f"{path}: expected a header and at least one pose row, found {len(rows)} lines")
    header = [h.strip().lower() for h in rows[0]]
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:] if r], dtype=float)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric value in the pose rows: {e}") from e
    if data.ndim != 2 or data.shape[1] != len(header):
        raise ValueError(f"{path}: every row must have {len(header)} values like the header")
    index = {}
    for c, name in enumerate(header):
        m = _MATRIX_COL.search(name)
        if m:
            index[(int(m.group(1)), int(m.group(2)))] = c
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if all((r, c) in index for r in range(3) for c in range(4)):
        for (r, c), col in index.items():
            poses[:, r, c] = data[:, col]
    elif all(k in header for k in ("tx", "ty", "tz", "ax", "ay", "az")):
        params = data[:, [header.index(k) for k in ("tx", "ty", "tz", "ax", "ay", "az")]]
        poses = _params_to_matrix(params)
    else:
        raise ValueError(f"{path}: header {rows[0]} names neither the 4x4 matrix elements (m00..m23) "
                         "nor the 6-DOF columns tx,ty,tz,ax,ay,az")
    if not np.isfinite(poses).all():
        raise ValueError(f"{path}: poses contain NaN or infinity")
    return poses


def _params_to_matrix(params: np.ndarray) -> np.ndarray:
    from dc2core.geometry import params_to_matrix  # light (numpy only); one convention, in one place

    return params_to_matrix(params)


@dataclass(frozen=True)
class DC2Outputs:
    """What a finished ``dc2`` run left in ``out_dir`` (absent files are ``None``)."""

    out_dir: Path
    volume: Path
    segmentation: Path | None
    trajectory: Path | None
    report: dict


def collect_outputs(out_dir: str | Path) -> DC2Outputs:
    """Find the outputs of a finished run; the volume is required, the rest optional.

    File names come from ``report.json``'s ``files`` table when it has one (dc2
    may write ``.nrrd`` or ``.mha``), else the defaults ``volume.nii.gz`` etc.
    """
    out = Path(out_dir)
    report = {}
    if (out / REPORT_FILE).is_file():
        try:
            report = json.loads((out / REPORT_FILE).read_text(encoding="utf-8"))
        except ValueError as e:
            raise ValueError(f"{out / REPORT_FILE}: not valid JSON: {e}") from e
    files = report.get("files") if isinstance(report.get("files"), dict) else {}
    volume = out / files.get("volume", VOLUME_FILE)
    if not volume.is_file():
        found = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        raise ValueError(f"{out}: no {volume.name} in the dc2 output folder (found: {found or 'nothing'})")
    seg = out / files.get("segmentation", SEGMENTATION_FILE)
    traj = out / files.get("trajectory_csv", TRAJECTORY_FILE)
    return DC2Outputs(out_dir=out, volume=volume, segmentation=seg if seg.is_file() else None,
                      trajectory=traj if traj.is_file() else None, report=report)


def trust_text(report: dict) -> list[str]:
    """The headline of the panel: dc2's trust verdict, its reasons and the drift band (if any)."""
    trust = report.get("trust") if isinstance(report.get("trust"), dict) else None
    if trust is None:
        return []
    lines = [f"TRUST: {str(trust.get('verdict', '?')).upper()}"]
    lines += [f"  - {r}" for r in trust.get("reasons", [])]
    unc = report.get("uncertainty") if isinstance(report.get("uncertainty"), dict) else None
    if unc and "final_drift_mm_p90" in unc:
        lines.append(f"  drift band: the last frame is within {unc['final_drift_mm_p90']:.1f} mm of its estimated "
                     "place in 90 % of calibrated sweeps")
    return lines + [""]


def report_text(report: dict, *, indent: int = 0) -> str:
    """A readable, stable rendering of ``report.json`` for the module panel (trust verdict first)."""
    lines = trust_text(report) if indent == 0 else []
    pad = "  " * indent
    for key, value in report.items():
        if isinstance(value, dict):
            lines.append(f"{pad}{key}:")
            lines.append(report_text(value, indent=indent + 1))
        elif isinstance(value, float):
            lines.append(f"{pad}{key}: {value:.4g}")
        elif isinstance(value, list) and len(value) > 8:
            lines.append(f"{pad}{key}: [{len(value)} values]")
        else:
            lines.append(f"{pad}{key}: {value}")
    return "\n".join(line for line in lines if line)


def replay_transforms(poses_ras, spacing, frame_ijk_to_ras=None, image_affine=None) -> np.ndarray:
    """(T, 4, 4) parent transforms that move Slicer frame nodes to their reconstructed place.

    dc2 took pixel (I, J) = (column, row) as the image-frame point ``A @ (I*sx, J*sy, 0)``
    mm (``A`` = the sweep's non-rigid ``image_affine``, identity when None), so frame ``t``
    belongs at ``poses_ras[t] @ F @ A @ S @ ijk`` (``S`` = diag(sx, sy, 1, 1), ``F`` = LPS ->
    RAS). A frame node places ``ijk`` at ``frame_ijk_to_ras @ ijk``; the parent transform
    that corrects it is ``poses_ras[t] @ F @ A @ S @ inv(frame_ijk_to_ras)``. With
    ``frame_ijk_to_ras=None`` the frames are taken to sit at ``F @ S`` (how Slicer loads an
    ITK frame with identity direction and zero origin), so the result is ``poses_ras`` itself.
    """
    poses_ras = np.asarray(poses_ras, dtype=float)
    if frame_ijk_to_ras is None:
        return poses_ras.copy()
    sx, sy = (float(s) for s in spacing)
    affine = np.eye(4) if image_affine is None else np.asarray(image_affine, float)
    correction = LPS_TO_RAS @ affine @ np.diag([sx, sy, 1.0, 1.0]) @ np.linalg.inv(np.asarray(frame_ijk_to_ras, float))
    return poses_ras @ correction
