"""``read_sweep``: one entry point for every input format, plus masks and a poses CSV.

The reader is chosen by content first (HDF5 and NRRD magic bytes; a NRRD whose header is
PLUS's goes to the PLUS reader, any other to the Slicer one), then by extension (``.mha`` /
``.mhd`` metafile, video suffixes), then by a MetaImage-looking text header. A folder is read
as image frames. See docs/file-formats.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from ._common import case_name, check_spacing, image_files, read_image_folder

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_META_SUFFIXES = (".mha", ".mhd")
_NRRD_SUFFIXES = (".nrrd", ".nhdr")
_H5_SUFFIXES = (".h5", ".hdf5")
#: Where ``masks="auto"`` looks, in this order, after the input's own extension.
MASK_SUFFIXES = (".igs.mha", ".seq.mha", ".mha", ".mhd", ".igs.nrrd", ".seq.nrrd", ".nrrd")


def sweep_suffixes() -> tuple[str, ...]:
    """File suffixes :func:`read_sweep` reads (lower case; a folder of images is read too)."""
    from .dicom import DICOM_SUFFIXES
    from .nifti import NIFTI_SUFFIXES
    from .slicer_scene import SCENE_SUFFIXES
    from .video import VIDEO_SUFFIXES

    return (_META_SUFFIXES + _NRRD_SUFFIXES + _H5_SUFFIXES + NIFTI_SUFFIXES + tuple(VIDEO_SUFFIXES)
            + SCENE_SUFFIXES + DICOM_SUFFIXES)


def detect_format(path: Path) -> str:
    """``"plus-metafile"``, ``"plus-nrrd"``, ``"slicer-seq-nrrd"``, ``"slicer-scene"``, ``"tusrec-h5"``,
    ``"dicom"``, ``"dicom-series"`` (a folder of single-frame DICOM files), ``"nifti"``, ``"video"`` or
    ``"image-folder"``."""
    from .dicom import DICOM_SUFFIXES, dicom_files, is_bare_dicom
    from .nifti import NIFTI_SUFFIXES
    from .slicer_scene import SCENE_SUFFIXES
    from .video import VIDEO_SUFFIXES

    low = path.name.lower()
    known = (_META_SUFFIXES + _NRRD_SUFFIXES + _H5_SUFFIXES + NIFTI_SUFFIXES + VIDEO_SUFFIXES + SCENE_SUFFIXES
             + DICOM_SUFFIXES)
    if not path.exists():
        raise FileFormatError("no such file or folder", path=path)
    if path.is_dir():
        if low.endswith(known):
            raise FileFormatError(f"is a directory, expected a {Path(low).suffix} file", path=path)
        if not image_files(path) and (dicom_files(path) or (path / "DICOMDIR").is_file()):
            return "dicom-series"
        return "image-folder"
    if not path.is_file():
        raise FileFormatError("is not a regular file", path=path)
    with open(path, "rb") as fh:
        head = fh.read(132)  # as far as a DICOM file's magic, after its 128-byte preamble
    if not head:
        raise FileFormatError("empty file", path=path)
    if head.startswith(_HDF5_MAGIC):
        return "tusrec-h5"
    if head[128:132] == b"DICM" or low.endswith(DICOM_SUFFIXES):
        return "dicom"
    if low.endswith(".mrb"):
        if not head.startswith(b"PK"):
            raise FileFormatError("has a .mrb extension but is not a zip (a MRML bundle Slicer saves is one)", path=path)
        return "slicer-scene"
    if low.endswith(".mrml"):
        if b"<" not in head:
            raise FileFormatError("has a .mrml extension but is not XML", path=path)
        return "slicer-scene"
    if head.startswith(b"NRRD"):
        from .plus_nrrd import is_plus_nrrd

        return "plus-nrrd" if is_plus_nrrd(path) else "slicer-seq-nrrd"
    if low.endswith(_META_SUFFIXES):
        return "plus-metafile"
    if low.endswith(NIFTI_SUFFIXES):
        return "nifti"
    if low.endswith(VIDEO_SUFFIXES):
        return "video"
    if low.endswith(_NRRD_SUFFIXES + _H5_SUFFIXES):
        raise FileFormatError(f"has a {Path(low).suffix} extension but not its content (no magic bytes)", path=path)
    first = head.split(b"\n", 1)[0].strip().removeprefix(b"\xef\xbb\xbf")
    if first.split(b"=")[0].strip() in (b"ObjectType", b"NDims"):
        return "plus-metafile"
    if is_bare_dicom(path):  # a DICOM dataset without preamble, under a name such as IM000001
        return "dicom"
    raise FileFormatError(f"unknown extension {''.join(path.suffixes) or '(none)'!r}; expected .igs.mha/.seq.mha/"
                          ".mha/.mhd, .igs.nrrd/.seq.nrrd, a Slicer scene (.mrb/.mrml), a DICOM cine loop (.dcm), .h5, "
                          ".nii/.nii.gz, a video (.mp4, .avi, ...) or a folder of images", path=path)


def _read_mask_frames(path: Path) -> np.ndarray:
    """(T, H, W) mask frames from a metafile, a NRRD sequence or a folder of images."""
    if path.is_dir():
        return read_image_folder(path, what="mask")
    fmt = detect_format(path)
    if fmt == "plus-metafile":
        from .plus import read_frames

        return read_frames(path)[1]
    if fmt == "plus-nrrd":
        from .plus_nrrd import read_plus_nrrd_frames

        return read_plus_nrrd_frames(path)[1]
    if fmt == "slicer-seq-nrrd":
        from .slicer_seq import read_nrrd_frames

        return read_nrrd_frames(path)[0]
    raise FileFormatError(f"masks must be a metafile, a .igs.nrrd / .seq.nrrd or a folder of images, got {fmt}",
                          path=path)


def find_mask(path: Path) -> Path | None:
    """The ``NAME_mask...`` file or folder beside ``path`` that ``masks="auto"`` uses, or None."""
    name = case_name(path)
    own = path.name[len(name):]
    cands = [path.with_name(name + "_mask" + s) for s in ((own,) if own else ()) + MASK_SUFFIXES]
    cands.append(path.with_name(name + "_mask"))
    for c in cands:
        if c.is_file() or (c.is_dir() and image_files(c)):
            return c
    return None


def attach_masks(sweep: Sweep, mask_path: Path) -> Sweep:
    """Load masks and align them with the sweep's frames (dropped frames are dropped from masks too)."""
    m = _read_mask_frames(mask_path)
    t_file = int(sweep.meta.get("n_frames_in_file", sweep.n_frames))
    dropped = sweep.meta.get("dropped_frames") or []
    if m.shape[0] == t_file and dropped:
        m = np.delete(m, dropped, axis=0)
    if m.shape[0] != sweep.n_frames:
        raise SweepError(f"mask has {m.shape[0]} frames, the sweep {sweep.meta.get('source')} has "
                         f"{sweep.n_frames}" + (f" ({t_file} in the file)" if t_file != sweep.n_frames else ""),
                         path=mask_path)
    if m.shape[1:] != sweep.shape:
        raise SweepError(f"mask frames are {m.shape[2]}x{m.shape[1]} pixels, the sweep's are "
                         f"{sweep.shape[1]}x{sweep.shape[0]}", path=mask_path)
    return sweep.with_(masks=(m > 0).astype(np.uint8), meta={**sweep.meta, "masks": str(mask_path)})


def require_metric_spacing(sweep: Sweep) -> Sweep:
    """Refuse a sweep whose pixel spacing is a placeholder (``meta["spacing_placeholder"]``).

    PLUS files carry ``ElementSpacing = 1 1 1`` (the real pixel size lives in the calibration); a
    reader that finds nothing better marks the sweep instead of refusing it, and anything metric
    (compounding, volumes, millimetre motion) calls this first.

    Returns:
        ``sweep`` unchanged when its spacing is metric.

    Raises:
        SweepError: one line naming ``--pixel-spacing`` and ``--calibration``.
    """
    if not sweep.meta.get("spacing_placeholder"):
        return sweep
    sx, sy = sweep.spacing
    src = sweep.meta.get("spacing_source") or "the file"
    missing = sweep.meta.get("transforms_missing")  # a Slicer sequence's pixel-scaled transforms may give it
    raise SweepError(f"pixel spacing {sx:g} x {sy:g} mm from {src} is a placeholder (imaging depth "
                     f"{sweep.shape[0] * sy:.4g} mm): pass --pixel-spacing SX SY (mm) or --calibration FILE (a PLUS "
                     "device-set XML, a .tfm/.h5 or a 4x4 matrix)" + (f"; {missing}" if missing else ""),
                     path=sweep.meta.get("source"))


def with_calibration(sweep: Sweep, calibration, spacing, p) -> Sweep:
    """Spacing and image_affine of an untracked sweep (a video, an image folder, a live stream)
    from a calibration: its pixel scale (the column norms) and non-rigid residual, and
    ``meta["calibration"]`` (the file and how far it is from rigid, for report.json).

    Raises:
        SweepError: ``spacing`` given and more than 1 % from the calibration's pixel scale.
    """
    from .calibration import as_calibration

    cal = as_calibration(calibration, path=p)
    if spacing is not None:
        sp = check_spacing(spacing, path=p)
        if max(abs(sp[0] / cal.spacing[0] - 1), abs(sp[1] / cal.spacing[1] - 1)) > 0.01:
            raise SweepError(f"spacing={sp} disagrees with the calibration pixel scale ({cal.spacing[0]:.6g}, "
                             f"{cal.spacing[1]:.6g}) mm", path=p)
    return sweep.with_(spacing=cal.spacing, image_affine=cal.sweep_image_affine,
                       meta={**sweep.meta, "spacing_source": "calibration", "calibration": cal.summary(sweep.shape)})


def bmode_scale_rule(frames: np.ndarray):
    """The linear map :func:`to_bmode_scale` applies to ``frames`` (any shape): ``(lo, hi, offset,
    full, scale)``, values ``x`` becoming ``(x - offset) * scale`` (``offset..full`` onto 0..255;
    ``lo..hi``: the values' range), or None when they are left as they are (8-bit, or within
    0..255 and not within 0..1). ``dc2 live`` fixes its stream's scale with it (docs/live.md)."""
    f = np.asarray(frames)
    if f.dtype == np.uint8:
        return None
    lo, hi = float(f.min()), float(f.max())
    if lo >= 0 and hi <= 255 and not (0 < hi <= 1):
        return None
    offset, full = min(lo, 0.0), hi
    if lo >= 0 and hi <= 1:
        full = 1.0
    elif lo >= 0 and hi <= 65535 and np.array_equal(f, np.rint(f)):
        full = float(next(2 ** b - 1 for b in (10, 12, 14, 16) if hi <= 2 ** b - 1))
    scale = 255.0 / (full - offset) if full > offset else 1.0
    return lo, hi, offset, full, scale


def to_bmode_scale(sweep: Sweep) -> Sweep:
    """Frames of any other type brought to the 0..255 B-mode scale DC2's networks, field detection
    and volumes use (8-bit frames are returned as they are).

    Readers keep 16-bit, 32-bit and float frames as float32 values. Where they lie within
    0..255 they are left as they are (8-bit data stored wider), except that frames within 0..1
    (a normalised stack) are multiplied by 255. Whole non-negative numbers above 255 are read as
    integers of the smallest bit depth of 10, 12, 14 or 16 that holds them, whose full scale
    ``2**bits - 1`` becomes 255 (a 12-bit scanner's 0..4095, 8-bit data shifted into 16 bits:
    the sweep keeps the brightness it was recorded with). Anything else maps ``[min(lo, 0), hi]``
    of the whole sweep linearly onto 0..255. One factor for every frame, so the speckle
    statistics stay those of the file, and 0 stays black where no value is negative (the imaging
    field is found by brightness). ``meta["intensity"]`` records what was done (report.json's
    ``intensity``). (NaN and infinite values: ``Sweep`` refuses them.)
    """
    f = sweep.frames
    rule = bmode_scale_rule(f)
    if rule is None:
        return sweep
    lo, hi, offset, full, scale = rule
    frames = ((f - offset) * scale).astype(np.float32)
    info = {"input_range": [lo, hi], "full_scale": [offset, full], "offset": offset, "scale": scale,
            "note": f"frames' values {lo:.6g}..{hi:.6g} read on a {offset:.6g}..{full:.6g} scale and mapped "
                    f"linearly to the 0..255 B-mode scale ((x - {offset:.6g}) x {scale:.6g}) for the networks "
                    "and the volume"}
    return sweep.with_(frames=frames, meta={**sweep.meta, "intensity": info})


def read_sweep(path, *, masks="auto", spacing=None, image_to_probe=None, calibration=None,
               poses_csv=None, transforms=None, reference=None, tracking: str = "require",
               invalid_tracking: str = "drop", scene_image: str | None = None,
               orientation_sensor: str | None = None) -> Sweep:
    """Read a sweep from any supported format.

    Args:
        path: PLUS sequence (``.igs.mha``, ``.seq.mha``, ``.mha``, ``.mhd``, ``.igs.nrrd``), Slicer
            ``.seq.nrrd``, TUS-REC ``.h5``, a video (``.mp4``, ``.avi``, ...) or a folder of images.
        masks: ``"auto"`` (load ``NAME_mask.<ext>`` / ``NAME_mask/`` beside the input if present),
            a path (metafile, ``.seq.nrrd`` or folder of images), or None. Frame counts must match.
        spacing: (sx, sy) mm per pixel; required for videos, image folders and files without spacing.
        image_to_probe: (4, 4) rigid calibration, image frame in mm -> probe mm (PLUS files).
        calibration: a :class:`~dc2core.io.calibration.Calibration`, or a file
            :func:`~dc2core.io.calibration.read_calibration` reads (PLUS device-set XML, Slicer/ITK
            ``.tfm`` / ``.h5``, 4x4 text matrix, TUS-REC ``calib_matrix.csv``), or a TUS-REC dict
            ``{"spacing": (sx, sy), "image_to_tool": 4x4}``. PLUS: the Image -> Probe transform of
            the chain, applied as PLUS does (full affine); a device set's transforms all join the
            file's, so one without ImageToProbe (``TransducerToProbe``) works with a recording
            that carries the missing link (``ImageToTransducerTransform``). TUS-REC: required. Video / image
            folder: gives the pixel spacing. Slicer ``.seq.nrrd``: the fixed transform between the
            image and a recorded ProbeToReference, as in the Slicer scene.
        poses_csv: CSV of per-frame frame_to_world (index + 16 numbers); replaces any poses in the file.
        transforms: transform sequence metafile for a ``.seq.nrrd`` (default ``NAME_transforms.seq.mha``,
            else the folder's only transform sequence if it has as many items); other formats refuse it.
        reference: PLUS files: the world coordinate frame (default ``Reference``, else ``Tracker``).
        tracking: PLUS files and Slicer sequences: "require" (default; a file whose tracking cannot be used, e.g.
            ProbeToTracker without a calibration, is refused), "optional" (read it untracked,
            ``meta["tracking_unusable"]`` says why: what sensorless reconstruction wants) or
            "ignore" (never read poses).
        invalid_tracking: PLUS files and Slicer sequences: a frame whose image is OK but whose
            tracking status is not: "drop" (default: left out, image too, as PLUS does) or "keep"
            (kept, and the sweep returned untracked with ``meta["tracked_frames"]``; see
            :mod:`dc2core.io.dropout` and its :func:`~dc2core.io.dropout.read_all_images`).
        scene_image: a saved Slicer scene (``.mrb`` / ``.mrml``) with several image sequences: the
            one to read (:func:`~dc2core.io.slicer_scene.read_slicer_scene`); other formats refuse it.
        orientation_sensor: PLUS files and saved Slicer scenes: the per-frame transform of an
            orientation sensor (an IMU) on the probe, read into ``meta["orientation_sensor"]``
            (:func:`~dc2core.io.plus.orientation_readings`); other formats refuse it.

    Returns:
        Sweep with ``meta["source"]`` and ``meta["format"]``; frames on the 0..255 scale
        (:func:`to_bmode_scale`: other ranges are mapped onto it, ``meta["intensity"]``).

    Raises:
        FileFormatError: unreadable, truncated, unknown or hostile file.
        SweepError: inconsistent content (transforms, spacing, mask frame count).
    """
    p = Path(path)
    fmt = detect_format(p)
    if reference is not None and fmt not in ("plus-metafile", "plus-nrrd"):
        raise SweepError(f"reference= names a PLUS coordinate frame; a {fmt} file has none", path=p)
    if scene_image is not None and fmt != "slicer-scene":
        raise SweepError(f"scene_image= chooses an image sequence of a saved Slicer scene (.mrb / .mrml); a {fmt} "
                         "file holds one sweep", path=p)
    if transforms is not None and fmt != "slicer-seq-nrrd":
        raise SweepError(f"transforms= names the transform sequence of a Slicer .seq.nrrd; a {fmt} file carries its "
                         "own tracking (or pass poses_csv=)", path=p)
    if orientation_sensor is not None and fmt not in ("plus-metafile", "plus-nrrd", "slicer-scene"):
        raise SweepError(f"orientation_sensor= names an orientation sensor's per-frame transform in a PLUS recording "
                         f"(.igs.mha / .igs.nrrd) or a saved Slicer scene (.mrb / .mrml) that recorded it; a {fmt} "
                         "file has none: give the sweep angle itself (--sweep-angle)", path=p)
    if fmt in ("plus-metafile", "plus-nrrd"):
        kw = dict(spacing=spacing, image_to_probe=image_to_probe, calibration=calibration, reference=reference,
                  tracking=tracking, invalid_tracking=invalid_tracking, orientation_sensor=orientation_sensor)
        if fmt == "plus-metafile":
            from .plus import read_plus_sweep

            sweep = read_plus_sweep(p, **kw)
        else:
            from .plus_nrrd import read_plus_nrrd_sweep

            sweep = read_plus_nrrd_sweep(p, **kw)
    elif fmt == "slicer-seq-nrrd":
        from .slicer_seq import read_slicer_sweep

        sweep = read_slicer_sweep(p, transforms=transforms, spacing=spacing, calibration=calibration,
                                  tracking=tracking, invalid_tracking=invalid_tracking)
    elif fmt == "slicer-scene":
        from .slicer_scene import read_slicer_scene

        sweep = read_slicer_scene(p, image=scene_image, spacing=spacing, calibration=calibration, tracking=tracking,
                                  invalid_tracking=invalid_tracking, orientation_sensor=orientation_sensor)
    elif fmt in ("dicom", "dicom-series"):
        from .dicom import read_dicom_series, read_dicom_sweep

        if calibration is not None:
            raise SweepError("calibration= gives a tracked file's Image->Probe chain or a pixel size; a DICOM cine loop "
                             "is untracked and carries its pixel size (its ultrasound region): pass --pixel-spacing "
                             "if it has none", path=p)
        reader = read_dicom_sweep if fmt == "dicom" else read_dicom_series
        sweep = reader(p, spacing=spacing)
    elif fmt == "nifti":
        from .nifti import read_nifti_sweep

        if calibration is None:
            sweep = read_nifti_sweep(p, spacing=spacing)
        else:
            sweep = with_calibration(read_nifti_sweep(p, spacing=(1.0, 1.0)), calibration, spacing, p)
    elif fmt == "tusrec-h5":
        from .tusrec import read_tusrec_sweep

        sweep = read_tusrec_sweep(p, calibration=calibration)
    else:
        from .video import read_image_folder_sweep, read_video_sweep

        reader = read_video_sweep if fmt == "video" else read_image_folder_sweep
        if calibration is None:
            sweep = reader(p, spacing=spacing)
        else:
            sweep = with_calibration(reader(p, spacing=(1.0, 1.0)), calibration, spacing, p)
    sweep = to_bmode_scale(sweep)
    if poses_csv is not None:
        from .video import read_poses_csv

        sweep = sweep.with_(poses=read_poses_csv(poses_csv, sweep.n_frames),
                            meta={**sweep.meta, "pose_source": f"csv:{poses_csv}"})
    if isinstance(masks, str) and masks == "auto":
        found = find_mask(p)
        if found is not None:
            sweep = attach_masks(sweep, found)
    elif masks is not None:
        mp = Path(masks)
        if not mp.exists():
            raise FileFormatError("mask file or folder not found", path=mp)
        sweep = attach_masks(sweep, mp)
    return sweep
