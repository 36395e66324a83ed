"""Frames a reader leaves out, and what the tools do about them (docs/file-formats.md, "INVALID frames").

A PLUS (or Slicer) recording marks each frame's image and each per-frame transform with a status.
A frame whose image status is not OK has no image: it is always left out. A frame whose *tracking*
(a transform on the image-to-reference chain) is not OK still has its image:

- ``invalid_tracking="drop"`` (the readers' default, what tracked compounding and training get):
  the frame is left out, image too, as PLUS's VolumeReconstructor skips it.
- ``invalid_tracking="keep"``: the frame is kept and the sweep is returned *untracked* (a sweep
  carries a pose for every frame or none); ``meta["tracked_frames"]`` lists the positions of the
  frames whose tracking is valid. :func:`read_all_images` reads such a file for sensorless work:
  every image for the estimate, the tracked frames to score it on.

Every reader that drops frames records, in ``meta``:

- ``n_frames_in_file``; ``kept_frames`` (the file index of each frame of the sweep);
  ``dropped_frames`` (file indices left out);
- ``image_invalid_frames`` and ``tracking_invalid_frames`` (file indices, by reason: the second
  holds only frames whose image is OK);
- ``read_warnings``: one sentence per reason (report.json's ``warnings``, printed once by the CLI).

:func:`file_frames` and :func:`consecutive_runs` give training the runs of consecutive file frames,
so that no segment or gap spans a frame that was left out.
"""
from __future__ import annotations

import numpy as np

__all__ = ["frame_ranges", "dropout_meta", "file_frames", "consecutive_runs", "read_all_images"]

#: ``invalid_tracking=`` values (see the module docstring).
INVALID_TRACKING = ("drop", "keep")


def frame_ranges(indices) -> str:
    """``[3, 10, 11, 12, 20]`` -> ``"3, 10-12, 20"`` (file frame numbers, for messages)."""
    idx = sorted(int(k) for k in indices)
    parts, start = [], None
    for k, v in enumerate(idx):
        if start is None:
            start = v
        if k + 1 == len(idx) or idx[k + 1] != v + 1:
            parts.append(str(start) if start == v else f"{start}-{v}")
            start = None
    return ", ".join(parts)


def dropout_meta(n_file: int, image_ok, tracking_ok, *, tracking_what: str, invalid_tracking: str = "drop",
                 reason: str | None = None):
    """Which file frames a reader returns, and what it records about the others.

    Args:
        n_file: frames in the file.
        image_ok, tracking_ok: (n_file,) bool; ``tracking_ok`` all True for an untracked read.
        tracking_what: the transforms whose status decides ``tracking_ok`` (for the warning, e.g.
            ``"ProbeToTracker, ReferenceToTracker"``).
        invalid_tracking: "drop" or "keep" (module docstring).
        reason: why those frames have no tracking, for the warning (default: their transform
            status is not OK).

    Returns:
        (file indices of the frames returned, meta entries, read warnings).
    """
    if invalid_tracking not in INVALID_TRACKING:
        raise ValueError(f"invalid_tracking must be one of {INVALID_TRACKING}, got {invalid_tracking!r}")
    image_ok = np.asarray(image_ok, bool)
    tracking_ok = np.asarray(tracking_ok, bool)
    image_bad = np.flatnonzero(~image_ok)
    tracking_bad = np.flatnonzero(image_ok & ~tracking_ok)
    keep_untracked = invalid_tracking == "keep" and tracking_bad.size > 0
    kept = np.flatnonzero(image_ok if keep_untracked else image_ok & tracking_ok)
    meta = {"kept_frames": [int(k) for k in kept],
            "dropped_frames": [int(k) for k in np.setdiff1d(np.arange(n_file), kept)],
            "image_invalid_frames": [int(k) for k in image_bad],
            "tracking_invalid_frames": [int(k) for k in tracking_bad]}
    warnings = []
    why = reason or f"their transform status ({tracking_what}) is not OK"
    if image_bad.size:
        warnings.append(f"{image_bad.size} of {n_file} frames left out (file frames {frame_ranges(image_bad)}): "
                        "their image status is not OK")
    if tracking_bad.size and keep_untracked:
        valid = tracking_ok[kept]
        meta["tracked_frames"] = [int(k) for k in np.flatnonzero(valid)]
        warnings.append(f"{tracking_bad.size} of {n_file} frames have no valid tracking (file frames "
                        f"{frame_ranges(tracking_bad)}): {why}; their images are kept for the sensorless "
                        "estimate, and the tracking is compared with it on the "
                        f"other {int(valid.sum())} frames only")
    elif tracking_bad.size:
        warnings.append(f"{tracking_bad.size} of {n_file} frames left out, images too (file frames "
                        f"{frame_ranges(tracking_bad)}): {why}, as PLUS's VolumeReconstructor skips them")
    return kept, meta, warnings


def file_frames(sweep) -> np.ndarray:
    """(T,) the file frame number of each frame of ``sweep``: ``meta["kept_frames"]`` (or
    ``n_frames_in_file`` without ``dropped_frames``), else 0..T-1 (nothing known to be left out)."""
    t = sweep.n_frames
    kept = sweep.meta.get("kept_frames")
    if kept is None and sweep.meta.get("dropped_frames"):
        kept = np.setdiff1d(np.arange(int(sweep.meta.get("n_frames_in_file", t))), sweep.meta["dropped_frames"])
    kept = None if kept is None else np.asarray(kept, dtype=np.int64)
    if kept is None or kept.shape != (t,) or (np.diff(kept) <= 0).any():  # unknown, or a subset taken since
        return np.arange(t)
    return kept


def consecutive_runs(sweep) -> list[np.ndarray]:
    """The positions in ``sweep`` of each run of consecutive file frames (one run when no frame
    was left out): a gap between two frames of a run is one gap of the recording."""
    f = file_frames(sweep)
    cuts = np.flatnonzero(np.diff(f) != 1) + 1
    return np.split(np.arange(sweep.n_frames), cuts)


def read_all_images(path, *, masks="auto", tracking: str = "optional", **kw):
    """Read ``path`` for sensorless work: (sweep of every usable image, the tracked frames or None).

    Frames whose tracking is invalid keep their images (``invalid_tracking="keep"``): then the
    sweep is untracked, and the second value is ``sweep.subset(meta["tracked_frames"])`` with the
    valid poses (read a second time, so with every check of a tracked read): the estimate runs on
    every image and is scored on those frames only. Without such frames both values are the one
    sweep :func:`dc2core.io.read_sweep` returns (the second None when it is untracked).

    A mask given per *tracked* frame cannot cover the kept frames: then the file is read as a
    tracked one (frames left out) and a warning says so.
    """
    from ..errors import SweepError
    from .read import read_sweep

    tracked = read_sweep(path, masks=masks, tracking=tracking, **kw)
    if not tracked.meta.get("tracking_invalid_frames") or tracked.poses is None:
        return tracked, (tracked if tracked.poses is not None else None)
    try:
        sweep = read_sweep(path, masks=masks, tracking=tracking, invalid_tracking="keep", **kw)
    except SweepError as e:  # e.g. masks per tracked frame
        why = str(e).removeprefix(f"{path}: ")
        warn = (f"the frames with invalid tracking could not be kept for the estimate ({why}): they are left out, "
                "images too, and the estimate spans each dropout as one gap")
        meta = {**tracked.meta, "read_warnings": list(tracked.meta.get("read_warnings", [])) + [warn]}
        tracked = tracked.with_(meta=meta)
        return tracked, tracked
    idx = np.asarray(sweep.meta.get("tracked_frames", []), dtype=np.int64)
    if idx.shape != (tracked.n_frames,):
        raise SweepError(f"internal: {idx.size} tracked frames among the images, {tracked.n_frames} in the tracked "
                         "read", path=path)
    # the images' frames (their intensity scale, masks and timestamps), the tracked read's poses and meta
    truth = sweep.subset(idx).with_(poses=tracked.poses, meta={**tracked.meta, "tracked_subset_of": sweep.n_frames})
    return sweep, truth
