"""Classical (non-learned) motion estimators of the paper's Table I: linear motion and speckle
decorrelation, behind the estimator protocol (:mod:`dc2core.estimators.base`).

Both estimate the (T-1, 6) inter-frame motion ``inv(F_i) @ F_(i+1)`` of a sweep
(tx, ty, tz mm; ax, ay, az deg; see :mod:`dc2core.geometry`), are fitted on tracked
training sweeps, and are saved/loaded as small JSON files (:func:`load_baseline`).

- :class:`LinearMotion` (Prevost et al. 2018): the mean inter-frame motion of the
  training set, applied to every gap of a test sweep (a probe moved at constant speed).
- :class:`SpeckleDecorrelation` (after Gee et al. 2006 / Chang et al. 2003): in-plane
  translation from registering the two frames (phase correlation refined by ECC); elevational distance of each
  patch from the correlation of the (in-plane compensated) patches through a Gaussian
  decorrelation curve ``rho(d) = A exp(-d^2 / (2 s^2))`` calibrated per depth band on the
  training sweeps; a plane ``z = tz + c_x x + c_y y`` fitted through the patch distances
  gives tz and the tilts ax, ay. Known limits: correlation is blind to the *sign* of
  out-of-plane motion (the sign of the training-set mean tz is used for every gap, and
  the tilts take that sign), speckle that is not fully developed biases the distance,
  and the in-plane rotation az is not measured (the training-set mean is used).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DC2Error, SweepError
from ..geometry import poses_to_params
from .base import MotionEstimate, motion_estimate, save_json

__all__ = ["LinearMotion", "SpeckleDecorrelation", "inplane_shift", "patch_correlation", "fit_plane",
           "plane_to_params", "fit_gaussian_curve", "training_params", "no_sweeps_error"]


def training_params(sweep) -> np.ndarray:
    """(T-1, 6) true motion of one tracked training sweep (shared by every fitted estimator)."""
    poses = sweep.require_poses(why="fitting a motion estimator")
    sweep.require_frames(2, why="fitting a motion estimator")
    return poses_to_params(poses)


def no_sweeps_error() -> DC2Error:
    return DC2Error("fitting a motion estimator needs at least one tracked training sweep, got none")


@dataclass
class LinearMotion:
    """Constant motion: the mean (6,) inter-frame motion of the training gaps [mm, deg]."""

    params: np.ndarray | None = None
    kind = "linear"

    def fit(self, train_sweeps) -> np.ndarray:
        """Mean over every gap of every tracked training sweep; returns (6,) [mm, deg].

        ``train_sweeps`` may be any iterable (a generator reading one sweep at a time).
        """
        total, count = np.zeros(6), 0
        for s in train_sweeps:
            p = training_params(s)
            total += p.sum(axis=0)
            count += p.shape[0]
        if count == 0:
            raise no_sweeps_error()
        self.params = total / count
        return self.params

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        """The fitted mean motion for every one of the T-1 gaps of ``sweep``."""
        if self.params is None:
            raise DC2Error("LinearMotion.predict called before fit (or load)")
        sweep.require_frames(2, why="motion estimation")
        return motion_estimate(np.tile(self.params, (sweep.n_frames - 1, 1)))

    def describe(self) -> dict:
        return self.to_dict()

    def to_dict(self) -> dict:
        return {"kind": self.kind, "params": None if self.params is None else [float(v) for v in self.params]}

    @classmethod
    def from_dict(cls, d: dict) -> "LinearMotion":
        p = d.get("params")
        if p is None or len(p) != 6:
            raise DC2Error(f"a linear-motion model needs 6 params, got {p!r}")
        return cls(np.asarray(p, dtype=np.float64))

    def save(self, path) -> Path:
        return save_json(self.to_dict(), path)


# -- speckle decorrelation ----------------------------------------------------------


def _as_float(frame) -> np.ndarray:
    return np.asarray(frame, dtype=np.float32)


def inplane_shift(a, b) -> tuple[float, float]:
    """Sub-pixel shift (dcol, drow) of frame ``b``'s content relative to ``a``.

    Phase correlation gives a first estimate, refined by ECC maximisation
    (``cv2.findTransformECC``, translation only); the phase estimate is kept if ECC
    does not converge. A probe translation (tx, ty) mm within the plane moves the
    content of the next frame by (-tx/sx, -ty/sy) pixels, so ``tx = -dcol * sx``.
    """
    import cv2

    a, b = _as_float(a), _as_float(b)
    win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a - a.mean(), b - b.mean(), win)
    warp = np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float32)
    try:
        _, warp = cv2.findTransformECC(a, b, warp, cv2.MOTION_TRANSLATION,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5), None, 5)
    except cv2.error:  # flat or fully decorrelated frames: keep the phase-correlation estimate
        return float(dx), float(dy)
    return float(warp[0, 2]), float(warp[1, 2])


def _shift(frame, dx: float, dy: float):
    """Frame moved by (dx, dy) pixels with a Fourier (sinc) shift, which does not blur the
    speckle as a linear interpolation would; returns it and the (H, W) mask of pixels that
    did not wrap around."""
    from scipy import ndimage

    f = _as_float(frame)
    out = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(f), (dy, dx))).real.astype(np.float32)
    h, w = f.shape
    r = np.arange(h) - dy
    c = np.arange(w) - dx
    ok = ((r >= 0) & (r <= h - 1))[:, None] & ((c >= 0) & (c <= w - 1))[None, :]
    return out, ok


def patch_correlation(a, b, patch: int, margin: int, valid=None):
    """Pearson correlation of co-located square patches of two frames.

    Returns:
        rho (nr, nc), centre rows (nr,), centre cols (nc,) in pixels, usable (nr, nc) bool
        (patch inside ``valid`` and not flat).
    """
    a, b = _as_float(a), _as_float(b)
    h, w = a.shape
    nr, nc = (h - 2 * margin) // patch, (w - 2 * margin) // patch
    if nr < 1 or nc < 1:
        raise SweepError(f"frames of {h}x{w} pixels are too small for {patch}-pixel patches with a {margin}-pixel margin")
    sl = (slice(margin, margin + nr * patch), slice(margin, margin + nc * patch))

    def blocks(x):
        return x[sl].reshape(nr, patch, nc, patch).transpose(0, 2, 1, 3).reshape(nr, nc, -1).astype(np.float64)

    pa, pb = blocks(a), blocks(b)
    pa -= pa.mean(axis=-1, keepdims=True)
    pb -= pb.mean(axis=-1, keepdims=True)
    va, vb = (pa**2).sum(-1), (pb**2).sum(-1)
    ok = (va > 1e-9 * patch * patch) & (vb > 1e-9 * patch * patch)
    rho = np.where(ok, (pa * pb).sum(-1) / np.sqrt(np.maximum(va * vb, 1e-30)), 0.0)
    if valid is not None:
        ok &= blocks(np.asarray(valid, dtype=np.float32)).min(axis=-1) > 0
    rows = margin + patch * np.arange(nr) + (patch - 1) / 2
    cols = margin + patch * np.arange(nc) + (patch - 1) / 2
    return rho, rows, cols, ok


def fit_plane(z, x, y, weights=None) -> np.ndarray:
    """Least-squares plane ``z = c0 + c1 x + c2 y`` through signed elevational distances (mm)."""
    a = np.stack([np.ones_like(x), x, y], axis=1)
    w = np.ones_like(z) if weights is None else weights
    sw = np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(a * sw, z * sw[:, 0], rcond=None)
    return coef


def fit_gaussian_curve(d2, logrho):
    """``ln rho = ln A - d^2 / (2 s^2)`` by least squares -> (A, s mm); None if under-determined or not decaying."""
    d2, logrho = np.asarray(d2, dtype=np.float64), np.asarray(logrho, dtype=np.float64)
    if d2.size < 10 or np.ptp(d2) <= 0:
        return None
    slope, intercept = np.polyfit(d2, logrho, 1)
    if slope >= 0:
        return None
    return float(min(np.exp(intercept), 1.0)), float(np.sqrt(-1.0 / (2.0 * slope)))


def plane_to_params(coef) -> tuple[float, float, float]:
    """(c0, c1, c2) of ``z(x, y)`` -> (tz mm, ax deg, ay deg).

    Frame i+1's point (x, y, 0) lands at ``z = tz + R[2,0] x + R[2,1] y`` in frame i, with
    ``R = Rz Ry Rx``: ``R[2,0] = -sin(ay)``, ``R[2,1] = cos(ay) sin(ax)``.
    """
    c0, c1, c2 = (float(c) for c in coef)
    ay = np.arcsin(np.clip(-c1, -1, 1))
    ax = np.arcsin(np.clip(c2 / max(np.cos(ay), 1e-9), -1, 1))
    return c0, float(np.rad2deg(ax)), float(np.rad2deg(ay))


@dataclass
class SpeckleDecorrelation:
    """Speckle-decorrelation motion estimate (see the module docstring for the method).

    Attributes:
        patch: patch side, pixels. margin: pixels left out at each border.
        n_bands: depth bands, each with its own curve (A, s).
        rho_min: correlations below this are not used (decorrelated: no information).
        amplitude, sigma_mm: (n_bands,) fitted curve per band (after ``fit``).
        sign: sign of the elevational motion (the training-set mean tz).
        az_deg: in-plane rotation used for every gap (training-set mean).
    """

    patch: int = 16
    margin: int = 4
    n_bands: int = 4
    rho_min: float = 0.05
    amplitude: list = field(default_factory=list)
    sigma_mm: list = field(default_factory=list)
    sign: float = 1.0
    az_deg: float = 0.0
    kind = "decorrelation"

    # -- per gap -------------------------------------------------------------
    def _gap(self, a, b, valid):
        dx, dy = inplane_shift(a, b)
        moved, inside = _shift(b, -dx, -dy)
        valid = inside if valid is None else inside & np.asarray(valid, dtype=bool)
        rho, rows, cols, ok = patch_correlation(a, moved, self.patch, self.margin, valid)
        return dx, dy, rho, rows, cols, ok

    def _band_of(self, rows, h):
        edges = np.linspace(0, h, self.n_bands + 1)
        return np.clip(np.searchsorted(edges, rows, side="right") - 1, 0, self.n_bands - 1)

    def fit(self, train_sweeps) -> "SpeckleDecorrelation":
        """Calibrate the decorrelation curves on tracked sweeps (known elevational distances).

        ``train_sweeps`` may be any iterable (a generator reading one sweep at a time).
        """
        from ..geometry import relative_motion

        d2 = [[] for _ in range(self.n_bands)]
        lr = [[] for _ in range(self.n_bands)]
        total, count = np.zeros(6), 0
        for s in train_sweeps:
            p = training_params(s)
            total += p.sum(axis=0)
            count += p.shape[0]
            mot = relative_motion(s.poses)
            sx, sy = s.spacing
            h = s.shape[0]
            for i in range(s.n_frames - 1):
                _, _, rho, rows, cols, ok = self._gap(s.frames[i], s.frames[i + 1], s.field)
                yy, xx = np.meshgrid(rows * sy, cols * sx, indexing="ij")
                pts = np.stack([xx, yy, np.zeros_like(xx), np.ones_like(xx)], axis=-1)
                z = (pts @ mot[i].T)[..., 2]  # elevational position of frame i+1's patch in frame i
                band = np.broadcast_to(self._band_of(rows, h)[:, None], rho.shape)
                use = ok & (rho > self.rho_min)
                for k in range(self.n_bands):
                    m = use & (band == k)
                    d2[k].append(z[m] ** 2)
                    lr[k].append(np.log(np.minimum(rho[m], 1.0)))
        if count == 0:
            raise no_sweeps_error()
        mean = total / count
        self.sign = 1.0 if mean[2] >= 0 else -1.0
        self.az_deg = float(mean[5])
        self.amplitude, self.sigma_mm = [], []
        glob_d2 = np.concatenate([np.concatenate(v) for v in d2])
        glob_lr = np.concatenate([np.concatenate(v) for v in lr])
        g = fit_gaussian_curve(glob_d2, glob_lr)
        if g is None:
            raise DC2Error("cannot calibrate the decorrelation curve: the training sweeps give no usable "
                           "patch correlations (frames flat, or motion far beyond the speckle size)")
        for k in range(self.n_bands):
            c = fit_gaussian_curve(np.concatenate(d2[k]), np.concatenate(lr[k])) or g
            self.amplitude.append(c[0])
            self.sigma_mm.append(c[1])
        return self

    def distances(self, rho, rows, h) -> np.ndarray:
        """Unsigned elevational distance (mm) of patches with correlation ``rho`` at centre ``rows``."""
        band = self._band_of(rows, h)
        a = np.asarray(self.amplitude)[band][:, None]
        s = np.asarray(self.sigma_mm)[band][:, None]
        r = np.clip(rho, self.rho_min, None)
        return s * np.sqrt(2.0 * np.log(np.maximum(a / r, 1.0)))

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        """Motion of every gap of ``sweep`` [mm, deg].

        A gap with fewer than 3 usable patches carries no elevational information: its tz, ax
        and ay are set to 0, and the count of such gaps is a warning and
        ``details["gaps_without_elevation"]``.
        """
        if not self.sigma_mm:
            raise DC2Error("SpeckleDecorrelation.predict called before fit (or load)")
        sweep.require_frames(2, why="motion estimation")
        sx, sy = sweep.spacing
        h = sweep.shape[0]
        out = np.zeros((sweep.n_frames - 1, 6))
        blind = []
        if progress is not None:
            progress.stage("motion", total=len(out))
        for i in range(sweep.n_frames - 1):
            dx, dy, rho, rows, cols, ok = self._gap(sweep.frames[i], sweep.frames[i + 1], sweep.field)
            d = self.distances(rho, rows, h)
            yy, xx = np.meshgrid(rows * sy, cols * sx, indexing="ij")
            if ok.sum() >= 3:
                tz, ax, ay = plane_to_params(fit_plane(self.sign * d[ok], xx[ok], yy[ok]))
            else:  # nothing to correlate: no elevational information in this gap
                tz, ax, ay = 0.0, 0.0, 0.0
                blind.append(i)
            out[i] = (-dx * sx, -dy * sy, tz, ax, ay, self.az_deg)
            if progress is not None:
                progress.update(i + 1, len(out))
        warnings = []
        if blind:
            warnings.append(f"speckle decorrelation: {len(blind)} of {len(out)} gaps had fewer than 3 usable "
                            f"{self.patch}-pixel patches; their out-of-plane motion (tz, ax, ay) was set to 0")
        return motion_estimate(out, warnings=warnings, details={"gaps_without_elevation": blind})

    def describe(self) -> dict:
        return self.to_dict()

    def to_dict(self) -> dict:
        return {"kind": self.kind, "patch": self.patch, "margin": self.margin, "n_bands": self.n_bands,
                "rho_min": self.rho_min, "amplitude": list(self.amplitude), "sigma_mm": list(self.sigma_mm),
                "sign": self.sign, "az_deg": self.az_deg}

    @classmethod
    def from_dict(cls, d: dict) -> "SpeckleDecorrelation":
        keys = ("patch", "margin", "n_bands", "rho_min", "amplitude", "sigma_mm", "sign", "az_deg")
        missing = [k for k in keys if k not in d]
        if missing:
            raise DC2Error(f"a decorrelation model needs the keys {keys}, missing {missing}")
        m = cls(**{k: d[k] for k in keys})
        if len(m.amplitude) != m.n_bands or len(m.sigma_mm) != m.n_bands:
            raise DC2Error(f"a decorrelation model needs {m.n_bands} curves, got {len(m.sigma_mm)}")
        return m

    def save(self, path) -> Path:
        return save_json(self.to_dict(), path)

