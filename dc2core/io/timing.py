"""Pairing a transform sequence with an image sequence by their index values (time).

A Slicer recording saves each sequence with the items it recorded: the images at the scanner's
frame rate, a tracker's transforms at its own, so the two can hold different numbers of items at
different times. Slicer's sequence browser pairs them by index value (an item whose index value lies
within the sequence's tolerance of the image's is taken as it is; between two items it shows the
previous one). For a volume the previous item is up to one tracker period late, so here a pose
between two transforms is interpolated as PLUS interpolates a tracker buffer
(``vtkPlusBuffer::GetInterpolatedStreamBufferItemFromTime``): the rotation by SLERP, the position
linearly, and only between two valid transforms at most :data:`MAX_GAP_S` apart. A frame outside
the transforms' time span (beyond :data:`TOLERANCE_S`), or next to an invalid transform, has no
pose: it counts as a frame with invalid tracking (:mod:`dc2core.io.dropout`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TOLERANCE_S", "MAX_GAP_S", "PAIRED_BY_TIME", "TimePairing", "same_index_values", "spans_overlap",
           "pair_by_time", "interpolate_matrix"]

#: Index values this close (s) are the same item: Slicer's default numeric index tolerance, and the
#: 3 decimals to which it rounds a transform sequence's timestamps on reading.
TOLERANCE_S = 1e-3
#: The phrase every time pairing's summary opens with (readers tell those notes apart by it).
PAIRED_BY_TIME = "paired by index value (time)"
#: The widest gap (s) between two transforms that a pose is interpolated over (PLUS's
#: ``MaxAllowedTimeDifference`` default).
MAX_GAP_S = 0.5


@dataclass
class TimePairing:
    """Per image frame: ``matrices`` (T, 4, 4) (NaN where none), ``ok`` (T,) bool, ``exact`` (T,)
    bool (an item at that index value, not interpolated), and the frames without a pose by reason:
    ``outside`` (before the first or after the last transform), ``gap`` (between transforms more than
    :data:`MAX_GAP_S` apart), ``invalid`` (next to a transform whose status is not OK)."""
    matrices: np.ndarray
    ok: np.ndarray
    exact: np.ndarray
    outside: list
    gap: list
    invalid: list

    def summary(self, n_items: int) -> str:
        """One sentence for a reader's warnings."""
        t, ex = int(self.ok.size), int(self.exact.sum())
        parts = [f"{PAIRED_BY_TIME}, as Slicer's sequence browser pairs them: {t} images, "
                 f"{n_items} transforms; {ex} {'frame' if ex == 1 else 'frames'} at a transform's own time, "
                 f"{int((self.ok & ~self.exact).sum())} interpolated between the two nearest (rotation by SLERP, "
                 "position linearly, as PLUS interpolates tracking)"]
        for what, frames in (("outside the transforms' time span", self.outside),
                             (f"between transforms more than {MAX_GAP_S:g} s apart", self.gap),
                             ("next to an invalid transform", self.invalid)):
            if frames:
                one = len(frames) == 1
                parts.append(f"{len(frames)} {'frame' if one else 'frames'} {what} {'has' if one else 'have'} no pose")
        return "; ".join(parts)


def same_index_values(a, b, tol: float = TOLERANCE_S) -> bool:
    """Whether two index value series are the same items (equal length, equal within ``tol``)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol))


def spans_overlap(image_ts, transform_ts, fraction: float = 0.5) -> bool:
    """Whether the transforms' time span covers at least ``fraction`` of the images' (both sorted
    or not; a single-instant image series counts as covered when it lies inside)."""
    a, b = np.asarray(image_ts, float), np.asarray(transform_ts, float)
    if a.size == 0 or b.size == 0:
        return False
    lo, hi = max(a.min(), b.min() - TOLERANCE_S), min(a.max(), b.max() + TOLERANCE_S)
    span = a.max() - a.min()
    if span <= 0:
        return bool(lo <= hi)
    return bool(hi - lo >= fraction * span)


def _polar(m3: np.ndarray):
    """(rotation, symmetric stretch) of a 3 x 3 linear part ``m3 = R @ S`` (a pixel-scaled
    transform keeps its scale apart from its rotation)."""
    u, s, vt = np.linalg.svd(m3)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    u[:, -1] *= d
    s = s.copy()
    s[-1] *= d
    r = u @ vt
    return r, vt.T @ np.diag(s) @ vt


def _quat(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(r).as_quat()


def interpolate_matrix(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """The 4 x 4 transform a fraction ``w`` (0..1) of the way from ``a`` to ``b``: rotation by
    SLERP (the shorter arc), stretch and translation linearly."""
    from scipy.spatial.transform import Rotation

    # Two mirrored transforms (a calibration whose third column is -(x cross y)): the reflection is
    # taken out as the same flip of the third axis on both, so that what is interpolated has det > 0
    # and one polar decomposition (with square pixels, the SVD's choice of the axis to flip is
    # arbitrary and differs from one transform to the next).
    mirror = np.linalg.det(a[:3, :3]) < 0 and np.linalg.det(b[:3, :3]) < 0
    j = np.diag([1.0, 1.0, -1.0]) if mirror else np.eye(3)
    ra, sa = _polar(a[:3, :3] @ j)
    rb, sb = _polar(b[:3, :3] @ j)
    qa, qb = _quat(ra), _quat(rb)
    if float(np.dot(qa, qb)) < 0:
        qb = -qb
    cos = float(np.clip(np.dot(qa, qb), -1.0, 1.0))
    ang = np.arccos(cos)
    if ang < 1e-9:
        q = qa
    else:
        q = (np.sin((1 - w) * ang) * qa + np.sin(w * ang) * qb) / np.sin(ang)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix() @ ((1 - w) * sa + w * sb) @ j
    out[:3, 3] = (1 - w) * a[:3, 3] + w * b[:3, 3]
    return out


def pair_by_time(image_ts, transform_ts, matrices, ok, *, tol: float = TOLERANCE_S,
                 max_gap: float = MAX_GAP_S) -> TimePairing:
    """Each image frame's transform from a transform sequence recorded at other times.

    Args:
        image_ts: (T,) the images' index values (s).
        transform_ts: (N,) the transforms' index values (s), in any order (sorted here).
        matrices: (N, 4, 4) the transforms (NaN where invalid).
        ok: (N,) bool, the transforms whose status is OK.
    """
    it = np.asarray(image_ts, float)
    tt = np.asarray(transform_ts, float)
    mats = np.asarray(matrices, float)
    good = np.asarray(ok, bool)
    order = np.argsort(tt, kind="stable")
    tt, mats, good = tt[order], mats[order], good[order]
    t = it.size
    out = np.full((t, 4, 4), np.nan)
    okf = np.zeros(t, bool)
    exact = np.zeros(t, bool)
    outside, gap, invalid = [], [], []
    for i, x in enumerate(it):
        near = int(np.argmin(np.abs(tt - x)))
        if abs(tt[near] - x) <= tol:  # an item at this index value: taken as it is
            if good[near]:
                out[i], okf[i], exact[i] = mats[near], True, True
            else:
                invalid.append(i)
            continue
        j = int(np.searchsorted(tt, x, side="right"))  # tt[j-1] < x < tt[j]
        if j == 0 or j == tt.size:
            outside.append(i)
            continue
        a, b = j - 1, j
        if tt[b] - tt[a] > max_gap:
            gap.append(i)
        elif not (good[a] and good[b]):
            invalid.append(i)
        else:
            out[i] = interpolate_matrix(mats[a], mats[b], (x - tt[a]) / (tt[b] - tt[a]))
            okf[i] = True
    return TimePairing(out, okf, exact, outside, gap, invalid)
