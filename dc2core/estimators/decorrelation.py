"""Speckle decorrelation between in-plane-compensated frames: the patch grid, the per-depth
decorrelation curves, and the plane through the patches' elevational distances (the
out-of-plane half of :class:`~dc2core.estimators.hybrid.HybridEstimator`; see its module
docstring for the method)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import DC2Error
from .classical import fit_gaussian_curve

__all__ = ["PatchGrid", "patch_grid", "compensated_correlations", "correlation_floor", "DepthCurve", "fit_plane_map",
           "smooth_gaps",
           "turn_costs", "reversal_signs", "sequence_signs"]


@dataclass(frozen=True)
class PatchGrid:
    """Patches of one frame geometry.

    Attributes:
        top_left: (P, 2) int (row, col) of each patch's first pixel.
        size: (rows, cols) of every patch, pixels (``patch_mm`` along both axes).
        band: (P,) depth row of each patch (0 = nearest the probe).
        centre_mm: (P, 2) (x, y) mm of each patch centre in the image frame.
    """

    top_left: np.ndarray
    size: tuple[int, int]
    band: np.ndarray
    centre_mm: np.ndarray


def _spread(lo: int, hi: int, n: int, size: int) -> np.ndarray:
    """Up to ``n`` starts evenly inside [lo, hi] (the ends left out: the field's first and last
    rows and columns are its worst speckle), at least ``size`` apart so that the patches do not
    overlap and their correlations are separate measurements."""
    n = max(1, min(n, int((hi - lo) / size) - 1))
    return np.round(np.linspace(lo, hi, n + 2)[1:-1]).astype(int)


def patch_grid(fld, spacing, *, n_depths: int, n_lateral: int, patch_mm: float) -> PatchGrid:
    """Lay ``n_depths`` x ``n_lateral`` patches of ``patch_mm`` inside the (H, W) field ``fld``."""
    fld = np.asarray(fld, dtype=bool)
    sx, sy = (float(v) for v in spacing)
    ph, pw = max(int(round(patch_mm / sy)), 4), max(int(round(patch_mm / sx)), 4)
    rows = np.nonzero(fld.any(axis=1))[0]
    if rows.size < ph:
        raise DC2Error(f"the imaging field ({rows.size} rows) is shallower than one {patch_mm} mm patch ({ph} rows)")
    r0, r1 = int(rows[0]), int(rows[-1]) + 1 - ph
    tops = _spread(r0, r1, n_depths, ph)
    tl, band = [], []
    for k, top in enumerate(tops):
        inside = fld[top:top + ph].all(axis=0)  # columns whose whole patch height is in the field
        run = np.convolve(inside, np.ones(pw), mode="valid") >= pw  # patch starts fully inside
        starts = np.nonzero(run)[0]
        if starts.size == 0:
            continue
        for c in _spread(int(starts[0]), int(starts[-1]), n_lateral, pw):
            if run[c]:
                tl.append((top, c))
                band.append(k)
    if len(tl) < 3:
        raise DC2Error(f"only {len(tl)} patches of {patch_mm} mm fit in the imaging field; need at least 3 "
                       "(frames too small for this patch size)")
    tl = np.array(tl, dtype=int)
    centre = np.stack([(tl[:, 1] + (pw - 1) / 2) * sx, (tl[:, 0] + (ph - 1) / 2) * sy], 1)
    return PatchGrid(top_left=tl, size=(ph, pw), band=np.array(band, dtype=int), centre_mm=centre)


def compensated_correlations(a, b, warp, grid: PatchGrid) -> np.ndarray:
    """(P,) Pearson correlation of ``a``'s patches and ``b`` resampled into ``a``'s frame.

    ``warp`` is the (2, 3) pixel warp ``A`` with ``b(q) = a(A q)`` (:func:`params_to_warp`);
    ``b_c(q) = b(A^-1 q)``. A flat patch has correlation NaN.
    """
    import cv2

    ph, pw = grid.size
    inv = np.linalg.inv(np.vstack([warp, [0.0, 0.0, 1.0]]))
    b32 = np.asarray(b, dtype=np.float32)
    out = np.full(len(grid.top_left), np.nan)
    for k, (r, c) in enumerate(grid.top_left):
        m = inv @ np.array([[1.0, 0.0, c], [0.0, 1.0, r], [0.0, 0.0, 1.0]])
        pb = cv2.warpAffine(b32, m[:2], (pw, ph), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE).astype(np.float64).ravel()
        pa = np.asarray(a[r:r + ph, c:c + pw], dtype=np.float64).ravel()
        pa, pb = pa - pa.mean(), pb - pb.mean()
        va, vb = float(pa @ pa), float(pb @ pb)
        if va > 1e-6 * pa.size and vb > 1e-6 * pb.size:  # a flat patch carries no speckle
            out[k] = float(pa @ pb) / math.sqrt(va * vb)
    return out


#: the lowest correlation floor :func:`correlation_floor` returns (a patch of noise alone)
MIN_FLOOR = 0.05


def correlation_floor(rho1, rho2) -> np.ndarray:
    """(P,) each patch's correlation at zero elevational distance, from one sweep's correlations of
    frames one and two apart.

    Electronic noise, in-plane registration residuals and the frames' own quantisation keep the
    correlation of a patch with the next frame below 1 however little the probe moved out of
    plane, and by how much depends on the sweep: its gain, TGC and noise level, and on the depth
    (the signal falls with attenuation, the noise does not). A curve calibrated on other sweeps
    then reads that shortfall as elevational distance. With the Gaussian decorrelation of a
    Gaussian elevational beam, ``rho_k = A exp(-k^2 u)`` for frames ``k`` apart at a locally
    steady speed (``u`` the gap's squared distance over the beam's width), so
    ``ln A = (4 ln rho_1 - ln rho_2) / 3``, with ``rho_1`` the geometric mean of the two gaps that
    frames two apart span. ``A`` is that value's median over the sweep (robust to the turns and
    jerks where the speed is not steady), clipped to [``MIN_FLOOR``, 1].

    Args:
        rho1: (G, P) correlations of consecutive frames (gap ``i``: frames ``i``, ``i + 1``).
        rho2: (G - 1, P) correlations of frames two apart (``i``, ``i + 2``).

    Returns:
        (P,) floors; 1 where a patch has no usable pair (its correlations are NaN anyway).
    """
    r1, r2 = np.asarray(rho1, float), np.asarray(rho2, float)
    if r1.ndim != 2 or r2.shape != (r1.shape[0] - 1, r1.shape[1]):
        raise DC2Error(f"correlation_floor needs (G, P) and (G - 1, P) correlations, got {r1.shape} and {r2.shape}")
    l1 = np.log(np.clip(r1, 1e-3, 1.0))
    l2 = np.log(np.clip(r2, 1e-3, 1.0))
    la = (2.0 * (l1[:-1] + l1[1:]) - l2) / 3.0  # NaN wherever a correlation is
    ok = np.isfinite(la)
    out = np.ones(r1.shape[1])
    for p in np.nonzero(ok.any(0))[0]:
        out[p] = math.exp(min(max(float(np.median(la[ok[:, p], p])), math.log(MIN_FLOOR)), 0.0))
    return out


def _pav_decreasing(y, w):
    """Weighted least-squares non-increasing fit (pool adjacent violators)."""
    blocks = []  # [value, weight, count]
    for v, wt in zip(y, w):
        blocks.append([v, wt, 1])
        while len(blocks) > 1 and blocks[-2][0] < blocks[-1][0]:
            v2, w2, n2 = blocks.pop()
            v1, w1, n1 = blocks.pop()
            blocks.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, n1 + n2])
    return np.concatenate([[v] * n for v, _, n in blocks])


@dataclass
class DepthCurve:
    """The decorrelation curve ``rho(d)`` of one depth row and its inverse ``d(rho)``, mm.

    Attributes:
        dist_mm, rho: knots (distance increasing, correlation non-increasing): the mean
            correlation of the patches in equal-count bins of calibrated distance ``|z|``.
        rho_var: the variance of the correlation around each knot.
        err_dist_mm, err_mean_mm, err_var: at distances ``err_dist_mm`` of the inverted curve, the
            mean true distance and the error variance around it, mm and mm^2 (:meth:`set_errors`).
        amplitude, sigma_mm: the Gaussian model ``rho = A exp(-d^2 / (2 s^2))`` fitted to the
            same data, used beyond the last knot (faster than anything calibrated).
    """

    dist_mm: list
    rho: list
    rho_var: list
    amplitude: float
    sigma_mm: float
    err_dist_mm: list = field(default_factory=list)
    err_mean_mm: list = field(default_factory=list)
    err_var: list = field(default_factory=list)

    @classmethod
    def fit(cls, rho, dist, n_bins: int = 10) -> "DepthCurve | None":
        rho, dist = np.asarray(rho, float), np.abs(np.asarray(dist, float))
        ok = np.isfinite(rho) & np.isfinite(dist)
        rho, dist = rho[ok], dist[ok]
        if rho.size < 20:
            return None
        order = np.argsort(dist)
        rho, dist = rho[order], dist[order]
        bins = np.array_split(np.arange(rho.size), max(2, min(n_bins, rho.size // 10)))
        kd = np.array([dist[b].mean() for b in bins])
        kr = _pav_decreasing(np.array([rho[b].mean() for b in bins]), np.array([len(b) for b in bins], float))
        kv = np.array([rho[b].var() for b in bins])
        use = rho > 0.02
        g = fit_gaussian_curve(dist[use] ** 2, np.log(np.clip(rho[use], 1e-3, 1.0)))
        amp, sig = g if g is not None else (float(kr[0]), max(float(kd[-1]), 1e-3))
        return cls(dist_mm=kd.tolist(), rho=kr.tolist(), rho_var=np.maximum(kv, 1e-6).tolist(),
                   amplitude=float(max(amp, kr[0])), sigma_mm=float(sig))

    def distance(self, rho) -> tuple[np.ndarray, np.ndarray]:
        """(distance mm, its variance mm^2) of correlations ``rho`` (NaN stays NaN).

        Between the knots the curve is inverted piecewise linearly; above the first knot it
        runs linearly to distance 0 at ``amplitude``; below the last knot it follows the
        Gaussian model's shape from there (at most 3 times the last knot's distance).
        """
        rho = np.asarray(rho, float)
        kd = np.concatenate([[0.0], self.dist_mm])
        kr = np.concatenate([[self.amplitude], self.rho])
        kv = np.concatenate([[self.rho_var[0]], self.rho_var])
        # strictly decreasing correlation knots (ties from pooling keep their first distance)
        keep = np.concatenate([[True], np.diff(kr) < -1e-9])
        kd, kr, kv = kd[keep], kr[keep], kv[keep]
        d = np.interp(-rho, -kr, kd)
        slope = np.abs(np.gradient(kr, kd)) if kd.size > 1 else np.ones(1)
        var = np.interp(-rho, -kr, kv / np.maximum(slope, 1e-3) ** 2)
        low = rho < kr[-1]
        if low.any():
            a, s = self.amplitude, self.sigma_mm
            g = lambda r: s * np.sqrt(2.0 * np.log(np.maximum(a / np.clip(r, 1e-3, None), 1.0)))  # noqa: E731
            base = max(float(g(kr[-1])), 1e-6)
            scale = np.minimum(g(rho[low]) / base, 3.0)
            d[low] = kd[-1] * scale
            var[low] = var[low] * scale ** 2
        return d, var

    def set_errors(self, rho, dist, n_bins: int = 8, *, debias: bool = True) -> None:
        """Calibrate :meth:`distance` against the true distances ``|dist|``: in equal-count bins of
        the inverted curve's distance, the mean true distance (non-decreasing; the estimate
        then averages to the truth, which a trajectory integrating it needs) and the error
        variance around it."""
        self.err_dist_mm, self.err_mean_mm, self.err_var = [], [], []
        est, _ = self.distance(rho)
        dist = np.abs(np.asarray(dist, float))
        ok = np.isfinite(est) & np.isfinite(dist)
        est, dist = est[ok], dist[ok]
        if est.size < 20:
            return
        order = np.argsort(est)
        bins = np.array_split(order, max(2, min(n_bins, est.size // 20)))
        centres = np.array([est[b].mean() for b in bins])
        means = -_pav_decreasing(-np.array([dist[b].mean() for b in bins]), np.array([len(b) for b in bins], float))
        if not debias:
            means = centres
        self.err_dist_mm = centres.tolist()
        self.err_mean_mm = means.tolist()
        self.err_var = [float(max(np.mean((dist[b] - m) ** 2), 1e-6)) for b, m in zip(bins, means)]

    def debiased(self, rho) -> tuple[np.ndarray, np.ndarray]:
        """(distance mm, calibrated error variance mm^2) of correlations ``rho`` (after :meth:`set_errors`)."""
        d, _ = self.distance(rho)
        if not self.err_var:
            return d, np.full(np.shape(d), np.nan)
        c, m = np.asarray(self.err_dist_mm), np.asarray(self.err_mean_mm)
        out = np.interp(d, c, m)
        beyond = d > c[-1]  # beyond the calibrated range: the inverted curve's growth, from the last bin
        out[beyond] = m[-1] + (d[beyond] - c[-1]) * (m[-1] / max(c[-1], 1e-6))
        return out, np.interp(d, c, self.err_var)

    def to_dict(self) -> dict:
        return {"dist_mm": self.dist_mm, "rho": self.rho, "rho_var": self.rho_var, "amplitude": self.amplitude,
                "sigma_mm": self.sigma_mm, "err_dist_mm": self.err_dist_mm, "err_mean_mm": self.err_mean_mm,
                "err_var": self.err_var}


def fit_plane_map(z, x, y, var, prior_mean, prior_cov, *, huber: float = 1.5, iterations: int = 3):
    """Plane ``z = c0 + c1 x + c2 y`` through noisy distances, with a Gaussian prior on ``c``.

    Minimises ``sum w_k (z_k - a_k c)^2 / var_k + (c - m)^T C^-1 (c - m)`` where ``w_k`` are Huber
    weights of the standardised residuals (re-estimated ``iterations`` times): the MAP plane
    under the calibrated prior ``N(m, C)`` of the motion's plane coefficients. The prior
    matters where the patches cannot separate the intercept (extrapolated to the image
    origin) from the depth slope; with informative patches the data dominate.

    Returns:
        (coef (3,), covariance (3, 3)) of ``(c0, c1, c2)``.
    """
    z, x, y, var = (np.asarray(v, float) for v in (z, x, y, var))
    a = np.stack([np.ones_like(x), x, y], 1)
    m = np.asarray(prior_mean, float)
    prec = np.linalg.pinv(np.asarray(prior_cov, float))
    w = 1.0 / var
    for _ in range(max(iterations, 1)):
        h = a.T @ (a * w[:, None]) + prec
        cov = np.linalg.pinv(h)
        coef = cov @ (a.T @ (w * z) + prec @ m)
        r = np.abs(z - a @ coef) / np.sqrt(var)
        w = np.minimum(1.0, huber / np.maximum(r, 1e-12)) / var
    return coef, cov


def smooth_gaps(values: np.ndarray, window: int) -> np.ndarray:
    """Centred moving mean of (T-1, P) per-gap values over ``window`` gaps (NaN ignored)."""
    if window <= 1:
        return values
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    k = np.ones(window)
    num = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, np.where(ok, v, 0.0))
    den = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, ok.astype(float))
    return np.where(den > 0, num / np.maximum(den, 1e-12), np.nan)


def turn_costs(d, d_pairs, var_pairs, *, max_mm: float, cap: float = 9.0) -> tuple[np.ndarray, np.ndarray]:
    """Costs of going on and of turning back at every inner frame of a sweep.

    Frames ``c - k`` and ``c + k`` around frame ``c`` are ``before + after`` apart if the probe
    went on (the sums of the ``k`` gaps' distances on either side) and ``|before - after|`` if it
    turned back at ``c``. Each hypothesis costs half the squared standardised misfit of the
    measured distance, per patch (capped at ``cap``: one odd patch is not evidence), summed over
    ``k`` and the patches. A pair whose going-on distance exceeds ``max_mm`` (beyond the
    calibrated curve, where the speckle has decorrelated and the distance saturates) says nothing.

    Args:
        d: (G, P) per-gap distances, mm.
        d_pairs, var_pairs: (G-1, K, P) distance (mm) and variance (mm^2) between frames
            ``c - k`` and ``c + k`` for ``c = 1 .. G-1``, ``k = 1 .. K`` (NaN where outside the sweep).

    Returns:
        (on, back), each (G-1,).
    """
    g, k_max = d.shape[0], d_pairs.shape[1]
    csum = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(np.nan_to_num(d), axis=0)])
    on, back = np.zeros(g - 1), np.zeros(g - 1)
    for c in range(1, g):
        for k in range(1, k_max + 1):
            if c - k < 0 or c + k > g:
                break
            before, after = csum[c] - csum[c - k], csum[c + k] - csum[c]
            dd, vv = d_pairs[c - 1, k - 1], var_pairs[c - 1, k - 1]
            ok = np.isfinite(dd) & np.isfinite(vv) & (before + after <= max_mm)
            if not ok.any():
                continue
            on[c - 1] += np.minimum((dd[ok] - (before + after)[ok]) ** 2 / vv[ok], cap).sum() / 2
            back[c - 1] += np.minimum((dd[ok] - np.abs(before - after)[ok]) ** 2 / vv[ok], cap).sum() / 2
    return on, back


def reversal_signs(on, back, *, penalty: float, back_cost: float, spacing: int = 2,
                   end_back_cost: float = 0.0) -> np.ndarray:
    """Elevational direction of every gap, +1 forwards (the calibration's way) or -1 back.

    ``on`` and ``back`` (G-1,) are the costs of going on and of turning at each inner frame
    (:func:`turn_costs`). The direction sequence of least total cost is found by dynamic
    programming over two states, forwards and back, with ``penalty`` per turn and ``back_cost``
    per gap spent going back: the sweep starts forwards and mostly goes forwards, so a stretch
    going back needs evidence at both of its ends (one turn seen and its return missed would
    otherwise reverse the rest of the sweep). A smooth turn favours turning at several frames in
    a row, so a turn is allowed only where its evidence (``on - back``) is the largest within
    ``spacing`` frames either side; turns are then at least that far apart. ``end_back_cost`` is
    charged for ending the sweep going back: a turn seen without its return (a stop with a
    wiggle, a reversal of a frame or two) then costs more than missing the turn, so one missed
    turn no longer reverses the rest of the sweep.

    Returns:
        (G,) +1 / -1.
    """
    on, back = np.asarray(on, float), np.asarray(back, float).copy()
    ev = on - back
    for c in range(len(ev)):
        if ev[c] < ev[max(c - spacing, 0):c + spacing + 1].max():
            back[c] = np.inf
    g = len(on) + 1
    best = np.zeros((g, 2))  # state 0: forwards, 1: back
    came = np.zeros((g, 2), dtype=int)
    best[0, 1] = np.inf
    for t in range(1, g):
        for s in (0, 1):
            stay, switch = best[t - 1, s] + on[t - 1], best[t - 1, 1 - s] + back[t - 1] + penalty
            best[t, s], came[t, s] = (stay, s) if stay <= switch else (switch, 1 - s)
            best[t, s] += back_cost * s
    states = np.zeros(g, dtype=int)
    states[-1] = int(np.argmin(best[-1] + np.array([0.0, end_back_cost])))
    for t in range(g - 1, 0, -1):
        states[t - 1] = came[t, states[t]]
    return np.where(states == 0, 1.0, -1.0)


def sequence_signs(d, d_pairs, var_pairs, *, max_mm: float, penalty: float, back_cost: float,
                   end_back_cost: float = 0.0, cap: float = 9.0, additivity: bool = True,
                   d_var=None) -> np.ndarray:
    """Elevational direction of every gap from all pairs at once, +1 forwards or -1 back.

    :func:`reversal_signs` scores each inner frame alone (went on, or turned exactly there) and
    then allows a turn only at a local maximum of its evidence; two true turns a frame or two
    apart (a short wiggle) cannot both be found, and a smooth turn looks like a turn at each of
    its frames. Here the direction sequence is scored as a whole: the pair of frames ``c - k``,
    ``c + k`` is ``|sum of the signed gap distances between them|`` apart at each patch (the
    patch's elevations add along the sweep), whatever the turns between them, and each pair
    costs half the squared standardised misfit of its measured distance per patch (capped at
    ``cap``), as in :func:`turn_costs`; ``penalty`` per turn, ``back_cost`` per gap going back,
    ``end_back_cost`` for ending going back, and the first gap goes forwards. A pair's window
    spans ``2k`` gaps, so the exact minimum is a dynamic programme whose state is the direction
    of the last ``2K - 1`` gaps (``K = d_pairs.shape[1]``; 128 states for ``K = 4``).

    The distances are not quite additive: a gap's distance is biased up where the motion is
    small (the estimate of ``|z|`` cannot be negative), so the measured distance of frames ``2k``
    apart falls short of the sum of its gaps' (medians 0.72-0.96 on tracked sweeps of three
    probes in a session check, docs/evaluation.md), and each gap turned back would then look like a better fit.
    With ``additivity`` (the default) the sum is multiplied by ``r_k``, the sweep's own median
    ratio of the measured pair distance to the sum of its gaps' distances (per ``k``, over every
    pair and patch: turns are few), measured on the sweep itself, so no tracking is needed.

    Args:
        d: (G, P) per-gap distances, mm.
        d_pairs, var_pairs: (G-1, K, P) distance (mm) and variance (mm^2) between frames
            ``c - k`` and ``c + k`` for ``c = 1 .. G-1``, ``k = 1 .. K`` (NaN where not measured).
        max_mm: a patch of a pair whose going-on distance (the sum of its gaps' distances) exceeds
            this says nothing (the speckle has decorrelated there: the distance saturates).

    Returns:
        (G,) +1 / -1.
    """
    d = np.nan_to_num(np.asarray(d, float))
    gv = None if d_var is None else np.nan_to_num(np.asarray(d_var, float))
    g = d.shape[0]
    k_max = int(np.asarray(d_pairs).shape[1]) if g > 1 else 0
    if g < 2 or k_max == 0:
        return np.ones(g)
    w = 2 * k_max  # gaps in the widest window
    n_pat = 1 << w
    bits = (np.arange(n_pat)[:, None] >> np.arange(w)[None, :]) & 1  # bit i: the direction of gap j - i
    sgn = 1.0 - 2.0 * bits  # (n_pat, w)
    ratio = _additivity(d, d_pairs, max_mm) if additivity else np.ones(k_max)
    add = np.zeros((g, n_pat))  # the cost of the pairs whose window ends at gap j, per pattern
    for j in range(g):
        hist = np.zeros((w, d.shape[1]))
        n_h = min(w, j + 1)
        hist[:n_h] = d[j - np.arange(n_h)]
        cum = np.cumsum(sgn[:, :, None] * hist[None], axis=1)  # (n_pat, w, P): signed sums of the last i+1 gaps
        plain = np.cumsum(hist, axis=0)  # (w, P): the going-on distances
        hv = np.zeros_like(hist)
        if gv is not None:
            hv[:n_h] = gv[j - np.arange(n_h)]
        pv = np.cumsum(hv, axis=0)  # the summed gaps' variances
        for k in range(1, k_max + 1):
            c = j - k + 1
            if c < 1 or c - k < 0:  # c <= g - 1 always: the window ends at gap j
                continue
            dd, vv = np.asarray(d_pairs[c - 1, k - 1], float), np.asarray(var_pairs[c - 1, k - 1], float)
            ok = np.isfinite(dd) & np.isfinite(vv) & (plain[2 * k - 1] <= max_mm)
            if not ok.any():
                continue
            den = vv[ok] + ratio[k - 1] ** 2 * pv[2 * k - 1, ok]
            mis = (dd[ok][None] - ratio[k - 1] * np.abs(cum[:, 2 * k - 1, ok])) ** 2 / den[None]
            add[j] += np.minimum(mis, cap).sum(axis=1) / 2
    n_st = 1 << (w - 1)  # the state: directions of the last w - 1 gaps (bit 0 the newest)
    ns = np.arange(n_st)
    newest = ns & 1
    prev_newest = (ns >> 1) & 1
    best = np.full(n_st, np.inf)
    best[0] = add[0, 0]  # the first gap goes forwards; the gaps before it count as forwards, and weigh nothing
    came = np.zeros((g, n_st), dtype=np.int64)
    for j in range(1, g):
        cand = np.stack([best[(ns >> 1) | (t << (w - 2))] + add[j, ns | (t << (w - 1))] for t in (0, 1)])
        top = np.argmin(cand, axis=0)
        came[j] = (ns >> 1) | (top << (w - 2))
        best = cand[top, ns] + penalty * (newest != prev_newest) + back_cost * newest
    state = int(np.argmin(best + np.where(newest == 1, end_back_cost, 0.0)))
    states = np.zeros(g, dtype=int)
    for j in range(g - 1, -1, -1):
        states[j] = state & 1
        state = int(came[j, state]) if j > 0 else state
    return np.where(states == 0, 1.0, -1.0)


def _additivity(d, d_pairs, max_mm: float) -> np.ndarray:
    """(K,) per ``k``: the median over the sweep's pairs and patches of the distance of frames
    ``c - k``, ``c + k`` over the sum of the ``2k`` gap distances between them (1 where none;
    clipped to [0.5, 1.5])."""
    g, k_max = d.shape[0], d_pairs.shape[1]
    csum = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(d, axis=0)])
    out = np.ones(k_max)
    for k in range(1, k_max + 1):
        c = np.arange(k, g - k + 1)
        if not len(c):
            continue
        plain = csum[c + k] - csum[c - k]
        dd = np.asarray(d_pairs[c - 1, k - 1], float)
        ok = np.isfinite(dd) & (plain <= max_mm) & (plain > 1e-6)
        if ok.sum() >= 10:
            out[k - 1] = float(np.clip(np.median(dd[ok] / plain[ok]), 0.5, 1.5))
    return out
