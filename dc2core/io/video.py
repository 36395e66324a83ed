"""Untracked frames from a video (``.mp4`` / ``.avi`` / ...) or a folder of images, plus poses CSV.

Neither source carries the pixel spacing, so the caller must give ``spacing=(sx, sy)`` mm.
Poses, when known, come from a CSV with one row per frame: the frame index, then the 16
numbers of its ``frame_to_world`` (mm) row-major; a header row is allowed. This is the
layout of the pipeline's ``trajectory.csv``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FileFormatError, ResourceError, SweepError
from ..sweep import Sweep
from ._common import MAX_DECODED_BYTES, case_name, check_matrices, check_spacing, read_image_folder

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")
#: Refuse to decode a video whose grey frames would exceed this many bytes.
MAX_VIDEO_BYTES = MAX_DECODED_BYTES


def _need_spacing(spacing, path) -> tuple[float, float]:
    if spacing is None:
        raise SweepError("videos and image folders carry no pixel spacing: pass --pixel-spacing SX SY (mm; "
                         "spacing=(sx, sy) in Python, or a pixel_spacing column in a dc2 batch manifest)", path=path)
    return check_spacing(spacing, path=path)


def read_video_frames(path: str | Path, *, with_count: bool = False):
    """Decode every frame of a video as (T, H, W) uint8 grey (OpenCV ``VideoCapture``); with
    ``with_count`` also the frame count its container declares (0 where it declares none)."""
    import cv2

    p = Path(path)
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise FileFormatError("cannot open the video (corrupt, or a codec OpenCV lacks)", path=p)
        declared = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        declared = int(declared) if np.isfinite(declared) and 0 < declared < 1e9 else 0
        out: list[np.ndarray] = []
        total = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            if out and g.shape != out[0].shape:
                raise FileFormatError(f"video frame {len(out)} is {g.shape}, frame 0 is {out[0].shape}", path=p)
            total += g.nbytes
            if total > MAX_VIDEO_BYTES:
                raise ResourceError(f"the video decodes to more than {MAX_VIDEO_BYTES >> 30} GiB of frames", path=p)
            out.append(g.astype(np.uint8, copy=False))
    finally:
        cap.release()
    if not out:
        raise FileFormatError("the video holds no decodable frame (corrupt or empty)", path=p)
    return (np.stack(out), declared) if with_count else np.stack(out)


def read_poses_csv(path: str | Path, n_frames: int) -> np.ndarray:
    """Read (n_frames, 4, 4) frame_to_world poses (mm) from a CSV: ``index, m00, m01, ..., m33``.

    Rows may come in any order but the indices must be exactly 0 .. n_frames-1. Lines
    starting with ``#`` and one leading header row are skipped. A header that names ``frame``
    (or ``index``) and ``m00`` .. ``m33`` picks those columns, so that a CSV with more, such as
    the pipeline's ``trajectory.csv`` with its ``centre_std_mm`` and ``corner_std_mm``, reads too.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError("poses CSV not found" if not p.exists() else "expected a CSV file, got a folder", path=p)
    rows: list[list[float]] = []
    first, cols, n_cols = True, None, 0
    with open(p, encoding="utf-8-sig", errors="replace") as fh:  # -sig: a spreadsheet's byte-order mark
        for n, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [x.strip().strip('"').strip() for x in s.replace(";", ",").split(",")] \
                if "," in s or ";" in s else s.split()
            while len(parts) > 17 and parts[-1] == "":  # a spreadsheet's trailing commas
                parts.pop()
            header, first = first, False
            if cols is not None:  # the header named the columns: those, whatever else the rows hold
                if len(parts) != n_cols:
                    raise FileFormatError(f"line {n} has {len(parts)} values, its header names {n_cols} columns",
                                          path=p)
                parts = [parts[c] for c in cols]
            try:
                vals = [float(x) for x in parts]
            except ValueError as e:
                if header:  # one header row; with frame and m00..m33 it names the columns (trajectory.csv's more)
                    names = [x.lower() for x in parts]
                    want = [f"m{r}{c}" for r in range(4) for c in range(4)]
                    if all(w in names for w in want):
                        index = next((names.index(k) for k in ("frame", "index") if k in names), 0)
                        cols, n_cols = [index] + [names.index(w) for w in want], len(names)
                    continue
                raise FileFormatError(f"line {n} is not numeric: {s[:60]!r}", path=p) from e
            if len(vals) != 17:
                raise FileFormatError(f"line {n} has {len(vals)} values, expected 17 (index + 16 of a 4x4)", path=p)
            rows.append(vals)
    if not rows:
        raise FileFormatError("poses CSV holds no pose rows", path=p)
    a = np.array(rows)
    idx = a[:, 0]
    if not np.isfinite(idx).all():
        k = int(np.argmin(np.isfinite(idx)))
        raise SweepError(f"pose row {k + 1} has frame index {float(idx[k])!r}; expected whole numbers 0..{n_frames - 1}",
                         path=p)
    if not np.all(idx == np.round(idx)) or sorted(idx.astype(int).tolist()) != list(range(n_frames)):
        raise SweepError(f"poses CSV has {len(rows)} rows with indices {idx.min():g}..{idx.max():g}; "
                         f"expected each of 0..{n_frames - 1} exactly once for {n_frames} frames", path=p)
    mats = a[np.argsort(idx), 1:].reshape(-1, 4, 4)
    check_matrices(mats, [f"pose of frame {k}" for k in range(n_frames)], path=p, rigid=True)
    return mats


def read_video_sweep(path: str | Path, *, spacing=None) -> Sweep:
    """Read a video file as an untracked (T, H, W) uint8 sweep; ``spacing`` (sx, sy) mm is required."""
    p = Path(path)
    sp = _need_spacing(spacing, p)
    frames, declared = read_video_frames(p, with_count=True)
    meta = {"source": str(p), "format": "video", "spacing_source": "spacing="}
    if declared > len(frames):  # a cut file decodes short; some containers overstate the count, so not refused
        meta["read_warnings"] = [f"the video's container declares {declared} frames, {len(frames)} could be decoded: "
                                 "the file may be truncated"]
    return Sweep(frames=frames, spacing=sp, name=case_name(p), meta=meta)


def read_image_folder_sweep(path: str | Path, *, spacing=None) -> Sweep:
    """Read a folder of images (sorted naturally: 2 before 10) as an untracked sweep."""
    p = Path(path)
    sp = _need_spacing(spacing, p)
    frames = read_image_folder(p)
    return Sweep(frames=frames, spacing=sp, name=p.name, meta={"source": str(p), "format": "image-folder",
                                                               "spacing_source": "spacing="})
