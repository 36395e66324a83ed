"""Reconstruction metrics of the DC2-Net paper and of the TUS-REC challenge, in mm.

Every metric is a pure function of arrays; nothing here reads files.

Convention
----------
Poses are (T, 4, 4) ``frame_to_world`` rigid transforms in mm. A pixel (row i, col j)
sits at (j * sx, i * sy, 0) in its frame's image frame. The predicted trajectory must
start at the true first pose: :func:`align_first` does that (a sensorless estimate
lives in frame 0's image frame until it is anchored).

Definitions (see docs/evaluation.md for the formulas):

- ``distance_error_mm``: mean over all T frames of the mean distance between the four
  ROI corner points mapped by the true and the predicted pose (paper, "distance error").
- ``frame_error_mm``: mean over the T-1 gaps of the mean corner distance between the
  true and the predicted *relative* pose ``inv(F_i) F_(i+1)`` applied to frame i+1's
  corners (no accumulation: "frame error").
- ``final_drift_mm``: the corner distance of the last frame (mean of its four corners).
  ``final_drift_centre_mm`` gives the ROI centre's distance too.
- ``drift_rate_percent``: 100 * final drift / sweep length, the sweep length being the
  path length of the ROI centre along the true trajectory (Luo et al.: "final drift
  divided by the sequence length").
- TUS-REC ``gpe_mm`` / ``lpe_mm``: mean distance over the pixels of every frame between
  their true and predicted positions, globally (in frame 0's coordinates, accumulated)
  and locally (in the previous frame's coordinates); ``gle_mm`` / ``lle_mm``: the same on
  given landmarks (frame, row, col).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import DC2Error, GeometryError
from .geometry import invert_rigid

__all__ = [
    "align_first", "roi_corners", "trajectory_metrics", "segmentation_metrics",
    "motion_correlation", "tilt_lever_mm", "pixel_errors", "landmark_errors", "paired_ttest", "TTest",
    "summarize",
]


def _poses(poses, what: str) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4) or p.shape[0] < 1:
        raise GeometryError(f"{what} must be (T, 4, 4) frame_to_world poses, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise GeometryError(f"{what} contain NaN or infinity")
    return p


def _pair(true_poses, pred_poses) -> tuple[np.ndarray, np.ndarray]:
    t, p = _poses(true_poses, "true poses"), _poses(pred_poses, "predicted poses")
    if t.shape != p.shape:
        raise GeometryError(f"true and predicted poses must have the same shape, got {t.shape} and {p.shape}")
    return t, p


def _spacing(spacing) -> tuple[float, float]:
    sp = tuple(float(s) for s in np.ravel(spacing))
    if len(sp) != 2 or not all(np.isfinite(s) and s > 0 for s in sp):
        raise DC2Error(f"spacing must be two positive mm values (sx, sy), got {spacing!r}")
    return sp


def align_first(pred, true) -> np.ndarray:
    """Re-anchor a predicted trajectory so that its first pose is the true first pose.

    Args:
        pred: (T, 4, 4) predicted frame_to_world (any world frame).
        true: (T, 4, 4) or (4, 4) true frame_to_world; only the first pose is used.

    Returns:
        (T, 4, 4) ``true[0] @ inv(pred[0]) @ pred[t]``: same relative motions as ``pred``.
    """
    p = _poses(pred, "predicted poses")
    t = np.asarray(true, dtype=np.float64)
    first = t if t.shape == (4, 4) else _poses(t, "true poses")[0]
    return first @ invert_rigid(p[0]) @ p


def roi_corners(frame_shape, spacing, roi=None) -> np.ndarray:
    """The four corner points of an ROI box as homogeneous image-frame points.

    Args:
        frame_shape: (H, W) pixels.
        spacing: (sx, sy) mm per pixel.
        roi: (row0, col0, row1, col1) half-open pixel box; default the full frame.
            The corners are the centres of pixels (row0, col0), (row0, col1-1),
            (row1-1, col0), (row1-1, col1-1).

    Returns:
        (4, 4) array, one homogeneous point (x, y, 0, 1) in mm per row.
    """
    h, w = (int(v) for v in frame_shape)
    sx, sy = _spacing(spacing)
    r0, c0, r1, c1 = (0, 0, h, w) if roi is None else (int(v) for v in roi)
    if not (0 <= r0 < r1 <= h and 0 <= c0 < c1 <= w):
        raise DC2Error(f"roi must be (row0, col0, row1, col1) inside a {h}x{w} frame with row0 < row1 and col0 < col1, got {roi!r}")
    rows = np.array([r0, r0, r1 - 1, r1 - 1], dtype=np.float64)
    cols = np.array([c0, c1 - 1, c0, c1 - 1], dtype=np.float64)
    return np.stack([cols * sx, rows * sy, np.zeros(4), np.ones(4)], axis=1)


def _point_distances(a, b, pts) -> np.ndarray:
    """(T, 4, 4), (T, 4, 4), (P, 4) -> (T, P) distances between a_t p and b_t p."""
    d = (a - b)[:, :3, :]  # (T, 3, 4): linear in the point
    return np.linalg.norm(np.einsum("tij,pj->tpi", d, pts), axis=-1)


def trajectory_metrics(true_poses, pred_poses, *, spacing, frame_shape, roi=None) -> dict:
    """Paper metrics of one sweep: distance error, frame error, final drift, drift rate.

    Args:
        true_poses: (T, 4, 4) true frame_to_world, mm.
        pred_poses: (T, 4, 4) predicted frame_to_world, mm, anchored at ``true_poses[0]``
            (see :func:`align_first`).
        spacing: (sx, sy) mm per pixel.
        frame_shape: (H, W) pixels.
        roi: optional (row0, col0, row1, col1) pixel box (the network's input patch);
            default the full frame.

    Returns:
        dict of floats: ``distance_error_mm``, ``frame_error_mm`` (NaN for T = 1),
        ``final_drift_mm``, ``final_drift_centre_mm``, ``sweep_length_mm``,
        ``drift_rate_percent`` (NaN when the sweep length is 0), ``n_frames``.
    """
    t, p = _pair(true_poses, pred_poses)
    corners = roi_corners(frame_shape, spacing, roi)
    centre = corners.mean(axis=0, keepdims=True)
    per_frame = _point_distances(t, p, corners).mean(axis=1)  # (T,)
    if t.shape[0] > 1:
        rel_t = invert_rigid(t[:-1]) @ t[1:]
        rel_p = invert_rigid(p[:-1]) @ p[1:]
        frame_error = float(_point_distances(rel_t, rel_p, corners).mean())
    else:
        frame_error = float("nan")
    c_true = (t @ centre[0])[:, :3]
    length = float(np.linalg.norm(np.diff(c_true, axis=0), axis=1).sum())
    final = float(per_frame[-1])
    return {
        "distance_error_mm": float(per_frame.mean()),
        "frame_error_mm": frame_error,
        "final_drift_mm": final,
        "final_drift_centre_mm": float(_point_distances(t[-1:], p[-1:], centre)[0, 0]),
        "sweep_length_mm": length,
        "drift_rate_percent": 100.0 * final / length if length > 0 else float("nan"),
        "n_frames": int(t.shape[0]),
    }


def segmentation_metrics(true_lab, pred_lab, voxel_volume_mm3) -> dict:
    """Dice and volume of two labelmaps on the same grid (label > 0 = prostate).

    Args:
        true_lab, pred_lab: same-shape arrays (any dimension).
        voxel_volume_mm3: volume of one voxel, mm^3.

    Returns:
        dict: ``dice`` (1.0 when both are empty), ``volume_true_cc``, ``volume_pred_cc``,
        ``volume_error_cc`` = |pred - true| (1 cc = 1000 mm^3).
    """
    a, b = np.asarray(true_lab) > 0, np.asarray(pred_lab) > 0
    if a.shape != b.shape:
        raise DC2Error(f"labelmaps must be on the same grid, got shapes {a.shape} and {b.shape}")
    vv = float(voxel_volume_mm3)
    if not (np.isfinite(vv) and vv > 0):
        raise DC2Error(f"voxel_volume_mm3 must be a positive number, got {voxel_volume_mm3!r}")
    na, nb = int(a.sum()), int(b.sum())
    inter = int(np.logical_and(a, b).sum())
    dice = 1.0 if na + nb == 0 else 2.0 * inter / (na + nb)
    vt, vp = na * vv / 1000.0, nb * vv / 1000.0
    return {"dice": dice, "volume_true_cc": vt, "volume_pred_cc": vp, "volume_error_cc": abs(vp - vt)}


def motion_correlation(true_params, pred_params) -> np.ndarray:
    """Per-DOF Pearson correlation over time of one sweep (paper Table IV).

    Args:
        true_params, pred_params: (T-1, 6) inter-frame motions (tx, ty, tz mm; ax, ay, az deg).

    Returns:
        (6,) correlation coefficients; NaN for a DOF where either series is constant
        or there are fewer than 2 gaps.
    """
    a, b = np.asarray(true_params, dtype=np.float64), np.asarray(pred_params, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 6 or a.shape != b.shape:
        raise DC2Error(f"motion parameters must both be (T-1, 6), got {a.shape} and {b.shape}")
    if a.shape[0] < 2:
        return np.full(6, np.nan)
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    den = np.sqrt((da**2).sum(axis=0) * (db**2).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (da * db).sum(axis=0) / den
    return np.where(den > 1e-12, r, np.nan)


def tilt_lever_mm(params) -> float:
    """How far above the image's origin (negative: below) a sweep pivots: the least-squares slope
    (mm per radian) of the per-gap elevational translation tZ on the tilt αX of (T-1, 6) motions
    [mm, deg].

    A tilt by ``a`` about an axis ``L`` mm above the origin moves the origin by ``L a`` along
    elevation, so a sweep about one pivot has tZ = L αX gap by gap. An estimator splits each gap's
    out-of-plane motion into these two from how the elevational distance grows with depth; the
    lever of its estimate against the tracked one shows how well it sees that growth
    (docs/evaluation.md, "A limit: the tilt's lever"). NaN with fewer than 3 gaps or no tilt.
    """
    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 6:
        raise DC2Error(f"motion parameters must be (T-1, 6), got {p.shape}")
    a = np.radians(p[:, 3])
    if len(p) < 3 or not np.isfinite(p[:, [2, 3]]).all() or np.ptp(a) <= 1e-12:
        return float("nan")
    da = a - a.mean()
    return float((da * (p[:, 2] - p[:, 2].mean())).sum() / (da ** 2).sum())


def _grid_axes(frame_shape, spacing, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel grid's x (columns) and y (rows) positions, mm, every ``step``-th pixel."""
    h, w = (int(v) for v in frame_shape)
    sx, sy = _spacing(spacing)
    if int(step) < 1:
        raise DC2Error(f"step must be a positive number of pixels, got {step!r}")
    return np.arange(0, w, step) * sx, np.arange(0, h, step) * sy


def _mean_grid_distance(a, b, xs, ys) -> np.ndarray:
    """(T,4,4), (T,4,4), grid axes -> (T,) mean over the grid of ``|a_t p - b_t p|``, p = (x, y, 0, 1).

    The difference is affine in p: ``u + x cx + y cy``; per frame and row ``v = u + y cy``, and
    ``|v + x cx|^2 = |v|^2 + 2 x v.cx + x^2 |cx|^2``: the same distances as transforming every
    pixel, with a few operations per pixel instead of a 3x4 product.
    """
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[:, :3, :]  # (T, 3, 4)
    cx, cy, u = d[:, :, 0], d[:, :, 1], d[:, :, 3]  # (T, 3)
    out = np.empty(d.shape[0])
    chunk = max(1, 4_000_000 // max(1, xs.size * ys.size))
    for s in range(0, d.shape[0], chunk):
        v = u[s:s + chunk, None, :] + ys[None, :, None] * cy[s:s + chunk, None, :]  # (t, H, 3)
        c0 = np.einsum("thi,thi->th", v, v)[:, :, None]
        c1 = 2 * np.einsum("thi,ti->th", v, cx[s:s + chunk])[:, :, None]
        c2 = np.einsum("ti,ti->t", cx[s:s + chunk], cx[s:s + chunk])[:, None, None]
        sq = c0 + xs[None, None, :] * (c1 + xs[None, None, :] * c2)  # (t, H, W)
        out[s:s + chunk] = np.sqrt(np.maximum(sq, 0.0)).mean(axis=(1, 2))
    return out


def pixel_errors(true_poses, pred_poses, *, spacing, frame_shape, step: int = 1) -> dict:
    """TUS-REC global and local pixel errors (GPE, LPE), mm.

    GPE: mean over frames t = 1..T-1 and pixels p of ``|inv(T_0) T_t p - inv(P_0) P_t p|``
    (each frame in frame 0's coordinates, so the errors accumulate). LPE: the same with
    ``inv(X_(t-1)) X_t`` (each frame in the previous frame's coordinates). Neither needs
    the trajectories anchored.

    Args:
        true_poses, pred_poses: (T >= 2, 4, 4) frame_to_world, mm.
        spacing: (sx, sy) mm. frame_shape: (H, W).
        step: use every ``step``-th pixel along rows and columns (1 = all pixels).

    Returns:
        dict: ``gpe_mm``, ``lpe_mm``.
    """
    t, p = _pair(true_poses, pred_poses)
    if t.shape[0] < 2:
        raise GeometryError(f"pixel errors need at least 2 frames, got {t.shape[0]}")
    xs, ys = _grid_axes(frame_shape, spacing, step)
    gt, gp = invert_rigid(t[0]) @ t[1:], invert_rigid(p[0]) @ p[1:]
    lt, lp = invert_rigid(t[:-1]) @ t[1:], invert_rigid(p[:-1]) @ p[1:]
    return {"gpe_mm": float(_mean_grid_distance(gt, gp, xs, ys).mean()),
            "lpe_mm": float(_mean_grid_distance(lt, lp, xs, ys).mean())}


def landmark_errors(true_poses, pred_poses, landmarks, *, spacing) -> dict:
    """TUS-REC global and local landmark errors (GLE, LLE), mm.

    Args:
        true_poses, pred_poses: (T, 4, 4) frame_to_world, mm.
        landmarks: (K, 3) rows (frame index, row, col) in pixels, 0-based as every DC2 pixel index
            (row/col may be fractional). A TUS-REC landmark file's row (frame, x, y) has 1-based
            x (column) and y (row): it is (frame, y - 1, x - 1) here.
        spacing: (sx, sy) mm.

    Returns:
        dict: ``gle_mm`` (landmark of frame t mapped to frame 0's coordinates by truth and
        by estimate; landmarks on frame 0 count with error 0), ``lle_mm`` (mapped to frame
        t-1's coordinates; landmarks on frame 0 are skipped; NaN if none is left).
    """
    t, p = _pair(true_poses, pred_poses)
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 3 or lm.shape[0] < 1:
        raise DC2Error(f"landmarks must be (K, 3) rows of (frame, row, col), got shape {lm.shape}")
    f = lm[:, 0].astype(int)
    if (f != lm[:, 0]).any() or f.min() < 0 or f.max() >= t.shape[0]:
        raise DC2Error(f"landmark frame indices must be integers in [0, {t.shape[0] - 1}]")
    sx, sy = _spacing(spacing)
    pts = np.stack([lm[:, 2] * sx, lm[:, 1] * sy, np.zeros(len(lm)), np.ones(len(lm))], axis=1)
    gt = invert_rigid(t[0]) @ t[f]
    gp = invert_rigid(p[0]) @ p[f]
    g = np.linalg.norm(np.einsum("kij,kj->ki", (gt - gp)[:, :3], pts), axis=1)
    loc = f > 0
    if loc.any():
        fl = f[loc]
        lt = invert_rigid(t[fl - 1]) @ t[fl]
        lp = invert_rigid(p[fl - 1]) @ p[fl]
        lle = float(np.linalg.norm(np.einsum("kij,kj->ki", (lt - lp)[:, :3], pts[loc]), axis=1).mean())
    else:
        lle = float("nan")
    return {"gle_mm": float(g.mean()), "lle_mm": lle}


class TTest(NamedTuple):
    statistic: float
    pvalue: float
    n: int


def paired_ttest(a, b) -> TTest:
    """Two-sided paired t-test (``scipy.stats.ttest_rel``) of per-case values a vs b.

    Pairs where either value is NaN are dropped; with fewer than 2 pairs left, or
    identical samples, the statistic and p-value are NaN.
    """
    from scipy import stats

    x, y = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise DC2Error(f"a paired t-test needs two samples of the same length, got {x.size} and {y.size}")
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.size < 2 or np.allclose(x, y, rtol=0, atol=0):
        return TTest(float("nan"), float("nan"), int(x.size))
    res = stats.ttest_rel(x, y)
    return TTest(float(res.statistic), float(res.pvalue), int(x.size))


def summarize(rows: list[dict], keys=None) -> dict:
    """Mean, sample standard deviation (ddof=1) and count per key, over the rows that have it.

    Args:
        rows: per-case metric dicts; a case may lack a key (no masks: no Dice), a key may be NaN.
        keys: which keys (default every key whose value is a number in any row, in the order they
            first appear: the union over the rows, not the first row's keys).

    Returns:
        ``{key: {"mean": m, "std": s, "n": n}}`` over the finite values of the rows that have the
        key; ``std`` is None (undefined, ``null`` in JSON) for a single value, ``mean`` and ``std``
        None for none.
    """
    def number(v) -> bool:
        return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))

    if keys is None:
        keys = []
        for r in rows:
            keys += [k for k, v in r.items() if number(v) and k not in keys]
    out = {}
    for k in keys:
        v = np.array([float(r[k]) for r in rows if k in r and number(r[k])], dtype=np.float64)
        v = v[np.isfinite(v)]
        out[k] = {"mean": float(v.mean()) if v.size else None,
                  "std": float(v.std(ddof=1)) if v.size > 1 else None,
                  "n": int(v.size)}
    return out
