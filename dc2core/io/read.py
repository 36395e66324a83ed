"""``read_sweep``: one entry point for every input format, plus masks and a poses CSV.

The reader is chosen by content first (HDF5 and NRRD magic bytes), then by extension
(``.mha`` / ``.mhd`` metafile, video suffixes), then by a MetaImage-looking text header.
A folder is read as image frames. See docs/file-formats.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from ._common import case_name, image_files, read_image_folder

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_META_SUFFIXES = (".mha", ".mhd")
_NRRD_SUFFIXES = (".nrrd", ".nhdr")
_H5_SUFFIXES = (".h5", ".hdf5")
#: Where ``masks="auto"`` looks, in this order, after the input's own extension.
MASK_SUFFIXES = (".igs.mha", ".seq.mha", ".mha", ".mhd", ".seq.nrrd", ".nrrd")


def sweep_suffixes() -> tuple[str, ...]:
    """File suffixes :func:`read_sweep` reads (lower case; a folder of images is read too)."""
    from .video import VIDEO_SUFFIXES

    return _META_SUFFIXES + _NRRD_SUFFIXES + _H5_SUFFIXES + tuple(VIDEO_SUFFIXES)


def detect_format(path: Path) -> str:
    """``"plus-metafile"``, ``"slicer-seq-nrrd"``, ``"tusrec-h5"``, ``"video"`` or ``"image-folder"``."""
    from .video import VIDEO_SUFFIXES

    low = path.name.lower()
    known = _META_SUFFIXES + _NRRD_SUFFIXES + _H5_SUFFIXES + VIDEO_SUFFIXES
    if not path.exists():
        raise FileFormatError("no such file or folder", path=path)
    if path.is_dir():
        if low.endswith(known):
            raise FileFormatError(f"is a directory, expected a {Path(low).suffix} file", path=path)
        return "image-folder"
    if not path.is_file():
        raise FileFormatError("is not a regular file", path=path)
    with open(path, "rb") as fh:
        head = fh.read(64)
    if not head:
        raise FileFormatError("empty file", path=path)
    if head.startswith(_HDF5_MAGIC):
        return "tusrec-h5"
    if head.startswith(b"NRRD"):
        return "slicer-seq-nrrd"
    if low.endswith(_META_SUFFIXES):
        return "plus-metafile"
    if low.endswith(VIDEO_SUFFIXES):
        return "video"
    if low.endswith(_NRRD_SUFFIXES + _H5_SUFFIXES):
        raise FileFormatError(f"has a {Path(low).suffix} extension but not its content (no magic bytes)", path=path)
    first = head.split(b"\n", 1)[0].strip()
    if first.split(b"=")[0].strip() in (b"ObjectType", b"NDims"):
        return "plus-metafile"
    raise FileFormatError(f"unknown extension {''.join(path.suffixes) or '(none)'!r}; expected .igs.mha/.seq.mha/"
                          ".mha/.mhd, .seq.nrrd, .h5, a video (.mp4, .avi, ...) or a folder of images", path=path)


def _read_mask_frames(path: Path) -> np.ndarray:
    """(T, H, W) mask frames from a metafile, a NRRD sequence or a folder of images."""
    if path.is_dir():
        return read_image_folder(path, what="mask")
    fmt = detect_format(path)
    if fmt == "plus-metafile":
        from .plus import read_frames

        return read_frames(path)[1]
    if fmt == "slicer-seq-nrrd":
        from .slicer_seq import read_nrrd_frames

        return read_nrrd_frames(path)[0]
    raise FileFormatError(f"masks must be a metafile, a .seq.nrrd or a folder of images, got {fmt}", path=path)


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


def read_sweep(path, *, masks="auto", spacing=None, image_to_probe=None, calibration=None,
               poses_csv=None, transforms=None) -> Sweep:
    """Read a sweep from any supported format.

    Args:
        path: PLUS metafile (``.igs.mha``, ``.seq.mha``, ``.mha``, ``.mhd``), Slicer ``.seq.nrrd``,
            TUS-REC ``.h5``, a video (``.mp4``, ``.avi``, ...) or a folder of images.
        masks: ``"auto"`` (load ``NAME_mask.<ext>`` / ``NAME_mask/`` beside the input if present),
            a path (metafile, ``.seq.nrrd`` or folder of images), or None. Frame counts must match.
        spacing: (sx, sy) mm per pixel; required for videos, image folders and files without spacing.
        image_to_probe: (4, 4) calibration, image frame in mm -> probe mm (PLUS ProbeToTracker files).
        calibration: TUS-REC calibration CSV path or ``{"spacing": (sx, sy), "image_to_tool": 4x4}``.
        poses_csv: CSV of per-frame frame_to_world (index + 16 numbers); replaces any poses in the file.
        transforms: transform sequence metafile for a ``.seq.nrrd`` (default ``NAME_transforms.seq.mha``).

    Returns:
        Sweep with ``meta["source"]`` and ``meta["format"]``.

    Raises:
        FileFormatError: unreadable, truncated, unknown or hostile file.
        SweepError: inconsistent content (transforms, spacing, mask frame count).
    """
    p = Path(path)
    fmt = detect_format(p)
    if fmt == "plus-metafile":
        from .plus import read_plus_sweep

        sweep = read_plus_sweep(p, spacing=spacing, image_to_probe=image_to_probe)
    elif fmt == "slicer-seq-nrrd":
        from .slicer_seq import read_slicer_sweep

        sweep = read_slicer_sweep(p, transforms=transforms, spacing=spacing)
    elif fmt == "tusrec-h5":
        from .tusrec import read_tusrec_sweep

        sweep = read_tusrec_sweep(p, calibration=calibration)
    elif fmt == "video":
        from .video import read_video_sweep

        sweep = read_video_sweep(p, spacing=spacing)
    else:
        from .video import read_image_folder_sweep

        sweep = read_image_folder_sweep(p, spacing=spacing)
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
