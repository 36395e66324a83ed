"""PLUS sequence files: metafiles (``.igs.mha``, ``.seq.mha``, ``.mha``, ``.mhd``) and, through
:mod:`.plus_nrrd`, ``.igs.nrrd``. Both go through :func:`plus_sweep`.

Reads the per-frame fields PLUS writes::

    Seq_Frame0000_<From>To<To>Transform = 16 numbers, row-major (ImageTo*: pixels -> mm)
    Seq_Frame0000_<From>To<To>TransformStatus = OK | INVALID | ...
    Seq_Frame0000_Timestamp = seconds
    Seq_Frame0000_ImageStatus = OK | INVALID     (Seq_Frame0000_Status in .igs.nrrd)

and ``UltrasoundImageOrientation`` (frames are flipped to MF). The transform chain is chosen
as PLUS's VolumeReconstructor does (:mod:`.plus_chain`). See docs/file-formats.md and docs/plus.md.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from . import metafile
from ._common import case_name, check_spacing, to_gray
from .calibration import Calibration, DeviceSet, as_calibration
from .dropout import dropout_meta
from .plus_chain import chain_ok, chain_poses, choose_chain, status_ok

_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")
#: Plausible imaging depth of a B-mode frame (rows x sy), mm; outside it the spacing is a placeholder.
PLAUSIBLE_DEPTH_MM = (10.0, 300.0)
#: ``tracking=`` values: use the file's tracking and refuse a file whose tracking cannot be used
#: ("require"), read such a file untracked and say why in ``meta["tracking_unusable"]``
#: ("optional", for sensorless reconstruction), or never read poses ("ignore").
TRACKING = ("require", "optional", "ignore")
#: Relative disagreement allowed between spacing= and the spacing a calibration or transform implies.
SPACING_AGREEMENT = 0.01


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


def is_placeholder_spacing(spacing, height: int) -> bool:
    """True for PLUS's ``1 1`` placeholder, or a spacing that makes the imaging depth
    (``height * sy``) implausible (outside :data:`PLAUSIBLE_DEPTH_MM`)."""
    sx, sy = (float(v) for v in spacing)
    lo, hi = PLAUSIBLE_DEPTH_MM
    return (sx, sy) == (1.0, 1.0) or not lo <= height * sy <= hi


def placeholder_note(spacing, source: str, height: int) -> str | None:
    """The note of a spacing read from the file itself (``source``: ``ElementSpacing``, ``space
    directions``) that :func:`is_placeholder_spacing` flags, else None. A reader that gets one sets
    ``meta["spacing_placeholder"]`` (see :func:`dc2core.io.require_metric_spacing`)."""
    if not is_placeholder_spacing(spacing, height):
        return None
    sx, sy = (float(v) for v in spacing)
    return (f"pixel spacing {sx:g} x {sy:g} mm from {source} looks like a placeholder (imaging depth "
            f"{height * sy:.4g} mm)")


def _timestamps(ff, keep) -> np.ndarray | None:
    stamps = [ff.fields[k].get("Timestamp") for k in keep]
    if any(s is None for s in stamps):
        return None
    try:
        arr = np.array([float(s) for s in stamps])
    except ValueError:
        return None
    return arr if np.isfinite(arr).all() else None


def _image_ok(fields: dict[str, str]) -> bool:
    status = fields.get("ImageStatus", fields.get("Status", "OK"))
    return status.strip().upper() == "OK"


def check_agrees(user_sp, sp, what: str, path) -> None:
    """Refuse a caller's spacing= more than :data:`SPACING_AGREEMENT` from the pixel scale of ``what``."""
    if user_sp is not None and max(abs(user_sp[0] / sp[0] - 1), abs(user_sp[1] / sp[1] - 1)) > SPACING_AGREEMENT:
        raise SweepError(f"spacing={user_sp} disagrees with the {what} pixel scale ({sp[0]:.6g}, {sp[1]:.6g}) mm",
                         path=path)


def _calibration(calibration, image_to_probe, user_sp, file_sp, path) -> Calibration | DeviceSet | None:
    if calibration is not None and image_to_probe is not None:
        raise SweepError("pass calibration= or image_to_probe=, not both", path=path)
    if image_to_probe is not None:
        sp = user_sp or (file_sp[0] if file_sp else None)
        if sp is None:
            raise SweepError("image_to_probe= is in mm, and the file gives no pixel spacing: pass spacing=(sx, sy) mm",
                             path=path)
        return Calibration.from_rigid(image_to_probe, sp, source="image_to_probe=")
    return None if calibration is None else as_calibration(calibration, path=path, device_set_ok=True)


def _tracking(ff, cal, image_ok, reference, p):
    """(chain, split of the kept frames) or (None, None) for an untracked file; SweepError when the
    file's tracking cannot be used."""
    chain = choose_chain(ff.transform_names(), cal, reference=reference, path=p)
    if chain is None:
        return None, None
    keep = np.flatnonzero(image_ok & chain_ok(chain, ff.fields))
    if keep.size == 0:
        raise SweepError(f"all transforms INVALID ({', '.join(n + 'Transform' for n in chain.frame_names)}): no "
                         "usable frame", path=p)
    split, _ = chain_poses(chain, ff.fields, keep, path=p)
    return chain, split


def sensor_key(name: str) -> str:
    """An orientation sensor's transform name without its ``Transform`` suffix (a recording's
    ``Seq_FrameNNNN_OrientationSensorToTrackerTransform``; PLUS Server streams it as
    ``OrientationSensorToTracker``): the name a user may give either way."""
    key = name.strip()
    return key[: -len("Transform")] if key.endswith("Transform") and key != "Transform" else key


def orientation_readings(ff: FrameFields, name: str, keep, path) -> dict:
    """An orientation sensor's readings for the frames ``keep``: ``{"name", "rotations" (K, 3, 3),
    "ok" (K,) bool}``. ``name`` is its per-frame transform (``OrientationSensorToTracker``, with or
    without the ``Transform`` suffix), as PLUS records an IMU on the probe (PhidgetSpatial, ...);
    a reading whose status is not OK, or absent, is not ok (its rotation NaN). The rotation is the
    matrix's nearest rotation (an orientation sensor's transform has no translation or scale).

    Raises:
        SweepError: no such transform in the file (the ones it has are listed), or a reading that is
            not a rotation (singular or mirrored).
    """
    from ._common import parse_numbers

    key = sensor_key(name)
    if key + "Transform" not in ff.names:
        have = ", ".join(sorted(ff.transform_names())) or "none"
        raise SweepError(f"orientation sensor {name!r}: the file has no {key}Transform (its per-frame transforms: "
                         f"{have})", path=path)
    keep = np.asarray(keep, dtype=np.int64)
    mats = np.full((len(keep), 4, 4), np.nan)
    ok = np.zeros(len(keep), dtype=bool)
    labels = []
    for i, k in enumerate(keep):
        f = ff.fields[k]
        labels.append(f"Seq_Frame{k:04d}_{key}Transform")
        if status_ok(f, key):
            mats[i] = parse_numbers(f[key + "Transform"], 16, what=labels[-1], path=path).reshape(4, 4)
            ok[i] = True
    return {"name": key + "Transform", "rotations": sensor_rotations(mats, ok, labels, path), "ok": ok}


def nearest_rotation(mat) -> tuple[np.ndarray | None, str]:
    """(the nearest rotation of a 4 x 4 (or 3 x 3) reading's linear part, "") or (None, why it is not
    an orientation sensor's reading: non-finite values, singular or mirrored). Checked before any
    decomposition: NumPy's SVD of an infinite matrix does not return."""
    m = np.asarray(mat, dtype=np.float64)[:3, :3]
    if not np.isfinite(m).all():
        return None, "non-finite values"
    u, sv, vt = np.linalg.svd(m)
    if sv.min() < 1e-6 * max(sv.max(), 1e-300):
        return None, "singular"
    if np.linalg.det(u @ vt) < 0:
        return None, "mirrored"
    return u @ vt, ""


def sensor_rotations(mats, ok, labels, path) -> np.ndarray:
    """(K, 3, 3) the nearest rotation of each orientation sensor reading ``mats`` (K, 4, 4) that is
    ``ok`` (NaN for the others).

    Raises:
        SweepError: a reading that is not a rotation (non-finite, singular or mirrored), named by its
            label.
    """
    rots = np.full((len(mats), 3, 3), np.nan)
    for i in np.flatnonzero(ok):
        r, why = nearest_rotation(mats[i])
        if r is None:
            raise SweepError(f"{labels[i]} is not a rotation ({why}): not an orientation sensor's reading", path=path)
        rots[i] = r
    return rots


def plus_sweep(h: metafile.MetaHeader, frames: np.ndarray, *, fmt: str, file_spacing=None, spacing=None,
               image_to_probe=None, calibration=None, reference=None, tracking: str = "require",
               invalid_tracking: str = "drop", orientation_sensor: str | None = None) -> Sweep:
    """A :class:`Sweep` from a PLUS header (per-frame fields) and its (T, H, W) MF frames.

    Args:
        h: the parsed header (:class:`~dc2core.io.metafile.MetaHeader`; ``h.path`` is the file).
        frames: (T, H, W) uint8 or float32, already in MF orientation.
        fmt: ``meta["format"]``.
        file_spacing: ((sx, sy), field name) the file's own spacing (ElementSpacing, space
            directions), or None. PLUS ignores it: it is used only when nothing better exists.
        spacing, image_to_probe, calibration, reference, tracking, invalid_tracking,
            orientation_sensor: as :func:`read_plus_sweep`.
    """
    p = h.path
    t, height = frames.shape[0], frames.shape[1]
    ff = frame_fields(h, t)
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    if tracking not in TRACKING:
        raise ValueError(f"tracking must be one of {TRACKING}, got {tracking!r}")
    cal = _calibration(calibration, image_to_probe, user_sp, file_spacing, p)
    image_ok = np.array([_image_ok(f) for f in ff.fields], dtype=bool)
    if not image_ok.any():
        raise SweepError("all frames have ImageStatus INVALID: no usable frame", path=p)
    chain = split = unusable = None
    try:
        if tracking != "ignore":
            chain, split = _tracking(ff, cal, image_ok, reference, p)
    except SweepError as e:
        if tracking == "require":
            raise
        unusable = str(e)
    track_ok = np.ones(t, bool) if chain is None else chain_ok(chain, ff.fields)
    keep, drop_meta, drop_warnings = dropout_meta(
        t, image_ok, track_ok, invalid_tracking=invalid_tracking,
        tracking_what="" if chain is None else ", ".join(chain.frame_names))
    untracked_kept = "tracked_frames" in drop_meta  # frames with invalid tracking kept: the sweep is untracked
    notes = [] if chain is None else list(chain.notes)
    if unusable is not None:
        notes.append("tracking unusable, read untracked: " + unusable.removeprefix(f"{p}: "))
    poses = affine = None
    source = None
    warnings: list[str] = []  # also in report.json's warnings (meta["read_warnings"])
    if chain is not None:
        from_cal = any(e.matrix is not None for e, _ in chain.steps[:1])
        poses, sp, affine = split.poses, split.spacing, split.image_affine
        source = "calibration" if from_cal else f"{chain.steps[0][0].name}Transform scale"
        if from_cal and image_to_probe is not None:
            source = "spacing=" if user_sp is not None else file_spacing[1]
        check_agrees(user_sp, sp, "calibration" if from_cal else f"{chain.steps[0][0].name}Transform", p)
        if (user_sp is None and file_spacing is not None and not is_placeholder_spacing(file_spacing[0], height)
                and max(abs(sp[0] / file_spacing[0][0] - 1), abs(sp[1] / file_spacing[0][1] - 1)) > 0.01):
            what = "the calibration" if from_cal else f"{chain.steps[0][0].name}Transform"
            warnings.append(f"{file_spacing[1]} {file_spacing[0][0]:g} x {file_spacing[0][1]:g} mm disagrees with the "
                            f"pixel scale of {what}, {sp[0]:.6g} x {sp[1]:.6g} mm, which is used as PLUS uses it; "
                            "transforms written in mm of the image frame instead of pixels (not PLUS's convention) "
                            "give this: check the file")
        if cal is not None and not any(e.matrix is not None for e, _ in chain.steps):
            notes.append(f"calibration unused: poses come from {chain.describe()}")
    elif isinstance(cal, DeviceSet):  # it places the image only with the file's per-frame transforms
        if unusable is not None:
            raise SweepError(unusable.removeprefix(f"{p}: ") + "; without that link the device set gives no pixel "
                             "spacing either", path=p)
        raise SweepError(f"the device set {cal.source} does not link Image to Probe by itself, and tracking='ignore' "
                         "reads none of the file's transforms: it gives no pixel spacing; pass a device set that "
                         "holds the ImageToProbe", path=p)
    elif cal is not None:
        sp, affine, source = cal.spacing, cal.sweep_image_affine, "calibration"
        check_agrees(user_sp, sp, "calibration", p)
        notes.append("untracked file: the calibration gives the pixel spacing only")
    elif user_sp is not None:
        sp, source = user_sp, "spacing="
    elif file_spacing is not None:
        sp, source = file_spacing
    else:
        raise SweepError("no pixel spacing in the file (no ElementSpacing, no ImageToReference scale): pass "
                         "spacing=(sx, sy) mm or calibration=", path=p)
    from_file = source == (file_spacing[1] if file_spacing else None)
    placeholder = placeholder_note(sp, source, height) if from_file else None
    dropped = drop_meta["dropped_frames"]
    notes += drop_warnings
    if placeholder:
        notes.append(placeholder)
    meta = {"source": str(p), "format": fmt, "n_frames_in_file": t, **drop_meta,
            "pose_source": None if chain is None else chain.describe(),
            "world": None if chain is None else chain.world, "orientation": orientation_flips(h)[2],
            "spacing_source": source, "spacing_placeholder": bool(placeholder)}
    if unusable is not None:
        meta["tracking_unusable"] = unusable
    warnings += drop_warnings
    if untracked_kept:  # the chain still gave the pixel scale and the image affine
        poses = None
    if cal is not None:
        meta["calibration"] = cal.summary(frames.shape[1:])
        if isinstance(cal, DeviceSet):  # how far from rigid the chain's image side (with the file's link) is
            meta["calibration"].update(spacing_mm=list(sp), rigid=affine is None,
                                       singular_values=[float(v) for v in split.singular_values])
    if orientation_sensor is not None:
        meta["orientation_sensor"] = orientation_readings(ff, orientation_sensor, keep, p)
    if notes:
        meta["note"] = "; ".join(notes)
    if warnings:
        meta["read_warnings"] = warnings
    kept = frames if not dropped else frames[keep]  # no 300 MB copy when nothing was dropped
    return Sweep(frames=kept, spacing=sp, poses=poses, timestamps=_timestamps(ff, keep), name=case_name(p),
                 meta=meta, image_affine=affine)


def read_plus_sweep(path: str | Path, *, spacing=None, image_to_probe=None, calibration=None,
                    reference=None, tracking: str = "require", invalid_tracking: str = "drop",
                    orientation_sensor: str | None = None) -> Sweep:
    """Read a PLUS sequence metafile into a :class:`Sweep` (no masks; see :func:`dc2core.io.read_sweep`).

    Args:
        path: ``.igs.mha`` / ``.seq.mha`` / ``.mha`` / ``.mhd``.
        spacing: (sx, sy) mm, used when nothing in the chain carries the pixel scale; it overrides
            ElementSpacing. With a calibration or an ImageToReference scale it must agree (1 %).
        image_to_probe: (4, 4) rigid calibration, image frame in **mm** -> probe mm (spacing from
            ``spacing=`` or ElementSpacing).
        calibration: a :class:`~dc2core.io.calibration.Calibration` or a file
            :func:`~dc2core.io.calibration.read_calibration` reads (PLUS device set, .tfm/.h5, 4x4
            text): the full pixel -> probe affine, applied as PLUS applies it. A device set's
            transforms all join the file's in one graph, so one that does not link Image to Probe
            by itself (``TransducerToProbe``, with a per-frame ``ImageToTransducerTransform``) works
            too (a :class:`~dc2core.io.calibration.DeviceSet`).
        reference: the world frame (default ``Reference``, else ``Tracker``); any frame the
            transforms reach, e.g. ``"Tracker"`` or a device set's ``"Phantom"``.
        tracking: "require" (default: a file whose tracking cannot be used, e.g. ProbeToTracker
            without a calibration, is refused), "optional" (read it untracked;
            ``meta["tracking_unusable"]`` says why) or "ignore" (never read poses).
        invalid_tracking: a frame whose image is OK but whose chain's transform status is not:
            "drop" (default: left out, image too, as PLUS's VolumeReconstructor skips it) or
            "keep" (kept; the sweep is then untracked and ``meta["tracked_frames"]`` lists the
            frames whose tracking is valid: what :func:`dc2core.io.dropout.read_all_images` uses).
        orientation_sensor: the per-frame transform of an orientation sensor on the probe (an IMU,
            e.g. ``OrientationSensorToTracker``): its readings for the frames kept are in
            ``meta["orientation_sensor"]`` (:func:`orientation_readings`); it is not part of the chain.

    Returns:
        Sweep with frames (T, H, W) in MF orientation, rigid poses (T, 4, 4) frame_to_world (mm,
        world = ``meta["world"]``), ``image_affine`` when the chain is not rigid, timestamps (s).
        Frames whose image status or whose chain's transform statuses are not OK are dropped, as
        PLUS skips them; their file indices are in ``meta["dropped_frames"]``, by reason in
        ``meta["image_invalid_frames"]`` / ``meta["tracking_invalid_frames"]``, the file index of each
        frame kept in ``meta["kept_frames"]``, and ``meta["read_warnings"]`` says so
        (:mod:`dc2core.io.dropout`).
        ``meta["spacing_placeholder"]`` is True when the spacing is the file's own and looks like
        a placeholder (see :func:`dc2core.io.require_metric_spacing`).
    """
    p = Path(path)
    h, frames = read_frames(p)
    es = _element_spacing(h)
    return plus_sweep(h, frames, fmt="plus-metafile", file_spacing=None if es is None else (es, "ElementSpacing"),
                      spacing=spacing, image_to_probe=image_to_probe, calibration=calibration, reference=reference,
                      tracking=tracking, invalid_tracking=invalid_tracking, orientation_sensor=orientation_sensor)
