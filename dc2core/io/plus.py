"""PLUS sequence metafiles (``.igs.mha``, ``.seq.mha``, ``.mha``, ``.mhd``): tracked frames.

Reads the per-frame fields PLUS writes::

    Seq_Frame0000_ImageToReferenceTransform = 16 numbers, row-major (pixels -> mm)
    Seq_Frame0000_ImageToReferenceTransformStatus = OK | INVALID
    Seq_Frame0000_ProbeToTrackerTransform / ReferenceToTrackerTransform / ImageToProbeTransform
    Seq_Frame0000_Timestamp = seconds
    Seq_Frame0000_ImageStatus = OK | INVALID

and ``UltrasoundImageOrientation`` (frames are flipped to MF). See docs/file-formats.md.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..geometry import invert_rigid
from ..sweep import Sweep
from . import metafile
from ._common import (as_matrix, case_name, check_matrices, check_spacing, parse_numbers,
                      split_pixel_scale, to_gray)

_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")
#: Pixel-scaled image-to-world transforms, in order of preference.
_IMAGE_TO_WORLD = ("ImageToReference", "ImageToTracker")


@dataclass(frozen=True)
class FrameFields:
    """Per-frame fields of a sequence metafile: ``fields[k][name]`` for frame k."""

    fields: list[dict[str, str]]
    names: set[str]

    def transform_names(self) -> set[str]:
        return {n[: -len("Transform")] for n in self.names if n.endswith("Transform")}


def frame_fields(h: metafile.MetaHeader, n_frames: int | None) -> FrameFields:
    """Collect ``Seq_FrameNNNN_*`` fields; frame numbers must lie in [0, n_frames).

    With ``n_frames=None`` (a transform-only sequence) the count is the highest frame number + 1.
    """
    found: list[tuple[int, str, str]] = []
    for key, value in h.fields.items():
        m = _FRAME_FIELD.match(key)
        if m:
            found.append((int(m.group(1)), m.group(2), value))
    if n_frames is None:
        n_frames = 1 + max((k for k, _, _ in found), default=-1)
    out: list[dict[str, str]] = [{} for _ in range(n_frames)]
    names: set[str] = set()
    for k, name, value in found:
        if k >= n_frames:
            raise FileFormatError(f"Seq_Frame{k:04d}_{name}: frame {k} but DimSize has {n_frames} frames", path=h.path)
        out[k][name] = value
        names.add(name)
    return FrameFields(out, names)


def orientation_flips(h: metafile.MetaHeader) -> tuple[bool, bool, str]:
    """(flip columns, flip rows, orientation) that bring ``UltrasoundImageOrientation`` to MF.

    First letter: where the image x axis (increasing column) points, M = marked side,
    U = unmarked side; second letter: where y (increasing row) points, F = far, N = near.
    MF is PLUS's and our convention; U flips columns, N flips rows. A third letter (3D) is ignored;
    ``??`` (unknown) leaves the frames as stored.
    """
    o = (h.get("UltrasoundImageOrientation") or "MF").strip().upper()
    if o.startswith("??"):  # "unknown" (Slicer and PLUS placeholder): frames are taken as stored
        return False, False, "??"
    if len(o) < 2 or o[0] not in "MU" or o[1] not in "FN":
        raise FileFormatError(f"UltrasoundImageOrientation = {o!r}, expected MF, MN, UF or UN", path=h.path)
    return o[0] == "U", o[1] == "N", o[:2]


def read_frames(path: str | Path) -> tuple[metafile.MetaHeader, np.ndarray]:
    """Header and (T, H, W) frames (uint8 or float32) flipped to MF orientation."""
    p = Path(path)
    h = metafile.read_header(p)
    dims = h.dims
    if len(dims) == 4 and dims[2] != 1 or len(dims) not in (2, 3, 4):
        raise FileFormatError(f"expected a 2D image or a (W, H, T) / (W, H, 1, T) sequence, got DimSize "
                              f"{' '.join(map(str, dims))}", path=p)
    if 0 in dims:
        raise FileFormatError(f"DimSize {' '.join(map(str, dims))} holds zero frames/pixels", path=p)
    arr = metafile.read_array(h)
    if len(dims) == 2:
        arr = arr[None]
    elif len(dims) == 4:  # (T, 1, H, W[, C])
        arr = arr[:, 0]
    frames = np.stack([to_gray(f) for f in arr]) if arr.ndim == 4 else arr
    if frames.dtype != np.uint8:
        frames = frames.astype(np.float32)
    flip_cols, flip_rows, _ = orientation_flips(h)
    if flip_cols:
        frames = frames[:, :, ::-1]
    if flip_rows:
        frames = frames[:, ::-1, :]
    return h, np.ascontiguousarray(frames)


def status_ok(ff: dict[str, str], name: str) -> bool:
    if name + "Transform" not in ff:
        return False
    return ff.get(name + "TransformStatus", "OK").strip().upper() == "OK"


def _matrices(ff: FrameFields, keep: np.ndarray, name: str, path) -> tuple[np.ndarray, list[str]]:
    labels = [f"Seq_Frame{k:04d}_{name}Transform" for k in keep]
    mats = np.stack([parse_numbers(ff.fields[k][name + "Transform"], 16, what=lab, path=path).reshape(4, 4)
                     for k, lab in zip(keep, labels)])
    return mats, labels


def _element_spacing(h: metafile.MetaHeader) -> tuple[float, float] | None:
    s = h.get("ElementSpacing")
    if s is None:
        return None
    parts = s.split()
    if len(parts) < 2:
        raise FileFormatError(f"ElementSpacing {s!r} has fewer than 2 values", path=h.path)
    try:
        return check_spacing((float(parts[0]), float(parts[1])), path=h.path)
    except (ValueError, SweepError) as e:
        raise FileFormatError(f"ElementSpacing {s!r} is not two positive numbers", path=h.path) from e


def resolve_poses(ff: FrameFields, *, path, image_to_probe=None) -> tuple[str, list[str], object]:
    """Choose how poses are made: returns (mode, transform names used, calibration or None).

    Modes: ``"pixel"`` (a pixel-scaled image-to-world transform, first name), ``"probe"``
    (probe-to-world chain and a calibration), ``"none"`` (untracked).
    """
    tn = ff.transform_names()
    for name in _IMAGE_TO_WORLD:
        if name in tn:
            return "pixel", [name], None
    for probe in ("ProbeToReference", "ProbeToTracker"):
        if probe in tn:
            used = [probe]
            if probe == "ProbeToTracker" and "ReferenceToTracker" in tn:
                used.append("ReferenceToTracker")
            if image_to_probe is not None:
                return "probe", used, as_matrix(image_to_probe, what="image_to_probe", path=path)
            if "ImageToProbe" in tn:
                return "probe", used + ["ImageToProbe"], None
            raise SweepError(f"the file has {probe} transforms but no image_to_probe calibration: pass "
                             "image_to_probe= (4x4, image frame in mm -> probe mm)", path=path)
    return "none", [], None


def _pixel_poses(ff, keep, name, user_sp, p):
    """Poses and spacing from a pixel-scaled image-to-world transform."""
    mats, labels = _matrices(ff, keep, name, p)
    poses, sp = split_pixel_scale(mats, labels, path=p)
    if user_sp is not None and max(abs(user_sp[0] / sp[0] - 1), abs(user_sp[1] / sp[1] - 1)) > 0.01:
        raise SweepError(f"spacing={user_sp} disagrees with the {name}Transform pixel scale "
                         f"({sp[0]:.6g}, {sp[1]:.6g}) mm", path=p)
    return poses, sp


def _probe_poses(ff, keep, used, calib, sp, p):
    """Poses (and spacing) from probe-to-world transforms and a calibration."""
    probe, lab = _matrices(ff, keep, used[0], p)
    check_matrices(probe, lab, path=p, rigid=True)
    if "ReferenceToTracker" in used:
        ref, lab_r = _matrices(ff, keep, "ReferenceToTracker", p)
        check_matrices(ref, lab_r, path=p, rigid=True)
        probe = invert_rigid(ref) @ probe
    if calib is None:  # per-frame ImageToProbe, pixel-scaled as PLUS writes it
        i2p, lab_c = _matrices(ff, keep, "ImageToProbe", p)
        calib, sp = split_pixel_scale(i2p, lab_c, path=p)
    poses = probe @ calib
    check_matrices(poses, [f"pose of Seq_Frame{k:04d}" for k in keep], path=p, rigid=True)
    return poses, sp


def _timestamps(ff, keep) -> np.ndarray | None:
    stamps = [ff.fields[k].get("Timestamp") for k in keep]
    if any(s is None for s in stamps):
        return None
    try:
        arr = np.array([float(s) for s in stamps])
    except ValueError:
        return None
    return arr if np.isfinite(arr).all() else None


def read_plus_sweep(path: str | Path, *, spacing=None, image_to_probe=None) -> Sweep:
    """Read a PLUS sequence metafile into a :class:`Sweep` (no masks; see :func:`dc2core.io.read_sweep`).

    Args:
        path: ``.igs.mha`` / ``.seq.mha`` / ``.mha`` / ``.mhd``.
        spacing: (sx, sy) mm, used when the poses do not carry the pixel scale; it overrides
            ElementSpacing. With an ImageToReference scale it must agree (1 %).
        image_to_probe: (4, 4) calibration, image frame in mm -> probe mm; needed (and used) for
            ProbeToTracker / ProbeToReference files without a per-frame ImageToProbe.

    Returns:
        Sweep with frames (T, H, W) in MF orientation, poses (T, 4, 4) frame_to_world (mm, world =
        the file's Reference, or Tracker when there is no ReferenceToTracker), timestamps (s).
        Frames with an INVALID transform or image status are dropped; their file indices are in
        ``meta["dropped_frames"]``, ``meta["n_frames_in_file"]`` is the original count.
    """
    p = Path(path)
    h, frames = read_frames(p)
    t = frames.shape[0]
    ff = frame_fields(h, t)
    mode, used, calib = resolve_poses(ff, path=p, image_to_probe=image_to_probe)
    ok = np.array([ff.fields[k].get("ImageStatus", "OK").strip().upper() == "OK" for k in range(t)])
    for name in used:
        ok &= np.array([status_ok(ff.fields[k], name) for k in range(t)])
    keep = np.flatnonzero(ok)
    if keep.size == 0:
        what = "all transforms INVALID" if used else "all frames have ImageStatus INVALID"
        raise SweepError(f"{what} ({', '.join(n + 'Transform' for n in used) or 'ImageStatus'}): no usable frame",
                         path=p)
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    poses = None
    if mode == "pixel":
        poses, sp = _pixel_poses(ff, keep, used[0], user_sp, p)
    else:
        sp = user_sp or _element_spacing(h)
        if sp is None and not (mode == "probe" and calib is None):
            raise SweepError("no pixel spacing in the file (no ElementSpacing, no ImageToReference scale): "
                             "pass spacing=(sx, sy) mm", path=p)
        if mode == "probe":
            poses, sp = _probe_poses(ff, keep, used, calib, sp, p)
    dropped = [int(k) for k in np.flatnonzero(~ok)]
    notes = []
    if dropped:
        notes.append(f"dropped {len(dropped)} frame(s) with INVALID status")
    if image_to_probe is not None and mode != "probe":
        notes.append(f"image_to_probe unused: poses come from {'+'.join(used) or 'nowhere (untracked)'}")
    meta = {"source": str(p), "format": "plus-metafile", "n_frames_in_file": t, "dropped_frames": dropped,
            "pose_source": "+".join(used) if used else None, "orientation": orientation_flips(h)[2]}
    if notes:
        meta["note"] = "; ".join(notes)
    kept = frames if not dropped else frames[keep]  # no 300 MB copy when nothing was dropped
    return Sweep(frames=kept, spacing=sp, poses=poses, timestamps=_timestamps(ff, keep), name=case_name(p),
                 meta=meta)
