"""Registration in-plane + speckle decorrelation out-of-plane, calibrated on tracked sweeps of
the user's probe (``kind = "hybrid"``; ``dc2 calibrate`` writes it).

Per gap ``i`` (frames ``a = I_i``, ``b = I_(i+1)``):

1. **In-plane** (tx, ty, az) by rigid registration on the imaging field
   (:mod:`dc2core.estimators.registration`).
2. **Compensation.** ``b`` is resampled into ``a``'s frame with that rigid motion, rotation
   included: ``b_c(q) = b(A^-1 q)`` with ``A`` the pixel warp of :func:`params_to_warp`
   (bicubic; only the patches are resampled).
3. **Patch correlations.** A grid of ``n_depths`` x ``n_lateral`` square patches of
   ``patch_mm`` inside the fan (depth rows evenly over the field's depth, lateral positions
   evenly over the field's width at that depth) at native resolution; each gives the Pearson
   correlation ``rho`` of ``a`` and ``b_c``, divided by the patch's **noise floor** (its
   correlation at zero elevational distance, measured on the sweep from frames one and two apart:
   :func:`~dc2core.estimators.decorrelation.correlation_floor`; ``noise_floor``).
4. **Per-depth curves** (calibration). On tracked sweeps the elevational distance ``|z|`` of
   every patch centre of ``b`` from ``a``'s plane is known; per depth row the curve
   ``d(rho) = E[|z| | rho]`` is the mean distance in equal-count bins of ``rho``, made
   non-increasing (pool-adjacent-violators), with the spread of ``|z|`` in each bin; below the
   calibrated range of ``rho`` the Gaussian decorrelation model fitted to the same data
   extends it. The mean, not an inverse of ``rho(d)``, is what a trajectory integrates
   without bias when only ``rho`` is seen; separate depth rows carry the depth dependence of
   the elevational beam, and with it the tilt: a rotation about the lateral axis moves the
   rows by different amounts.
5. **Plane.** The signed distances ``sign * d`` at the patch centres, weighted by the
   inverse spread of their bins, give the plane ``z = tz + c1 x + c2 y``
   (:func:`~dc2core.estimators.classical.fit_plane`) and so tz, ax, ay
   (:func:`~dc2core.estimators.classical.plane_to_params`).

**Sign.** Decorrelation measures ``|z|`` only: the speckle of one pair of frames cannot tell
forwards from backwards. ``sign`` is the dominant direction of the calibration sweeps'
elevational motion at the field's centre (``sign_agreement``: the fraction of calibration
gaps moving that way); it applies to the whole distance field, so tz, ax and ay keep the
relations the plane gives them (a tilt about an axis behind the field moves every patch the
same way). **Turning back** is seen from frames further apart (``detect_reversals``): frames
``c - k`` and ``c + k`` around a frame ``c`` where the probe turned are close (distance
``|before - after|``), while on a probe that went on they are ``before + after`` apart. The
pairs ``k = 1 .. turn_frames`` are compared on the in-plane-compensated patches with a second
set of per-depth curves calibrated on frames two apart, only where the going-on distance is
inside that curve's calibrated range (beyond it the speckle has decorrelated and says
nothing); a two-state dynamic programme (forwards / back, ``reversal_penalty`` per turn,
``back_cost`` per gap going back, turns at least 3 frames apart) chooses the directions, so a
stretch going back needs evidence at both of its ends. Known limits: a motion whose plane
crosses the field (a rotation about an axis inside it) is reconstructed wrongly there; a turn
made while the probe barely moves, or a reversal shorter than about 3 frames, is missed; a
sweep that mostly goes against the calibration's direction is reversed as a whole.

**Uncertainty.** ``std`` per gap: for tz, ax, ay the plane fit's covariance from the patch
spreads, scaled per DOF so that on the calibration sweeps the normalised errors have unit
RMS; for tx, ty, az the RMS registration error on the calibration sweeps (one value per DOF).
Both are measured on the calibration sweeps themselves, so they are optimistic for other
sweeps of the same probe and meaningless for another probe.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import DC2Error
from .base import MotionEstimate, motion_estimate, save_json
from .classical import no_sweeps_error, plane_to_params, training_params
from .decorrelation import (DepthCurve, PatchGrid, compensated_correlations, correlation_floor, fit_plane_map,
                            patch_grid, reversal_signs, smooth_gaps, turn_costs)
from .registration import (RegistrationConfig, params_to_warp, register_sweep, registration_warnings,
                           sweep_field)

__all__ = ["HybridEstimator"]


@dataclass
class HybridEstimator:
    """Registration in-plane + calibrated speckle decorrelation out-of-plane (module docstring).

    Attributes:
        registration: the in-plane registration's settings.
        n_depths, n_lateral, patch_mm: the patch grid.
        smooth_gaps: correlations are averaged over this many consecutive gaps (1 = none).
        debias: map each depth row's inverted curve to the mean true distance (see
            :meth:`DepthCurve.set_errors`); False keeps the plain inverse.
        detect_reversals: find where the probe turns back from frames two apart
            (:func:`~dc2core.estimators.decorrelation.reversal_signs`, with ``reversal_penalty``
            per turn and ``back_cost`` per gap going back, comparing frames up to ``turn_frames``
            either side of each frame); ``skip_curves`` are the depth rows' curves for frames two apart.
        noise_floor: divide every patch's correlations by its floor, the correlation it would have
            at zero elevational distance, measured on the sweep itself from frames one and two
            apart (:func:`~dc2core.estimators.decorrelation.correlation_floor`): a sweep noisier or
            less gained than the calibration's then does not read as faster. On for a new fit;
            models saved without the key (calibrated on raw correlations) keep it off.
        curves: one :class:`DepthCurve` per depth row (after ``fit``).
        sign: +1 / -1, the calibration sweeps' dominant elevational direction.
        sign_agreement: fraction of calibration gaps moving that way.
        prior_mean, prior_cov: (3,) and (3, 3) mean and covariance of the calibration motion's
            plane coefficients (tz, R[2,0], R[2,1]): the prior of the plane fit.
        fallback, spread: (6,) mean and std of the calibration motion (the out-of-plane motion and
            its std of a gap without usable patches).
        inplane_rms: (3,) RMS registration error (tx, ty mm; az deg) on the calibration sweeps.
        plane_scale: (3,) factors that make the plane fit's std match its errors there (tz, ax, ay).
        provenance: what it was calibrated on (written by ``dc2 calibrate``).
    """

    registration: RegistrationConfig = RegistrationConfig()
    n_depths: int = 4
    n_lateral: int = 3
    patch_mm: float = 5.0
    smooth_gaps: int = 1
    debias: bool = False
    detect_reversals: bool = True
    reversal_penalty: float = 10.0
    back_cost: float = 0.3
    turn_frames: int = 4
    noise_floor: bool = True
    curves: list = field(default_factory=list)
    skip_curves: list = field(default_factory=list)
    sign: float = 1.0
    sign_agreement: float = 1.0
    prior_mean: list = field(default_factory=lambda: [0.0] * 3)
    prior_cov: list = field(default_factory=lambda: np.eye(3).tolist())
    fallback: list = field(default_factory=lambda: [0.0] * 6)
    spread: list = field(default_factory=lambda: [0.0] * 6)
    inplane_rms: list = field(default_factory=lambda: [0.0] * 3)
    plane_scale: list = field(default_factory=lambda: [1.0] * 3)
    provenance: dict = field(default_factory=dict)
    kind = "hybrid"

    def __post_init__(self):
        if self.n_depths < 1 or self.n_lateral < 1 or not self.patch_mm > 0 or self.smooth_gaps < 1:
            raise DC2Error(f"a hybrid estimator needs n_depths, n_lateral, smooth_gaps >= 1 and patch_mm > 0, got "
                           f"{self.n_depths}, {self.n_lateral}, {self.smooth_gaps}, {self.patch_mm}")
        self.curves = [c if isinstance(c, DepthCurve) else DepthCurve(**c) for c in self.curves]
        self.skip_curves = [c if isinstance(c, DepthCurve) else DepthCurve(**c) for c in self.skip_curves]

    # -- measurements ------------------------------------------------------------------------
    def measure(self, sweep, *, progress=None) -> dict:
        """Registration and patch correlations of every gap: ``inplane`` (T-1, 3), ``rho``
        (T-1, P), the :class:`PatchGrid`, the registration's ``failed`` gaps and each patch's
        correlation ``floor`` (P,) (all ones without :attr:`noise_floor`; ``rho`` and the pairs'
        correlations are divided by it)."""
        sweep.require_frames(2, why="motion estimation")
        fld = sweep_field(sweep)
        grid = patch_grid(fld, sweep.spacing, n_depths=self.n_depths, n_lateral=self.n_lateral,
                          patch_mm=self.patch_mm)
        reg = register_sweep(sweep.frames, sweep.spacing, fld, self.registration, progress=progress)
        warps = [np.vstack([params_to_warp(*p, sweep.spacing), [0.0, 0.0, 1.0]]) for p in reg["params"]]
        f = sweep.frames
        rho = np.stack([compensated_correlations(f[i], f[i + 1], warps[i][:2], grid) for i in range(len(warps))])
        # frames c - k and c + k (b(q) = a(A_(c-k) ... A_(c+k-1) q)): did the probe go on or turn back at c?
        g, k_max = len(warps), self.turn_frames if self.detect_reversals else 0
        pairs = np.full((max(g - 1, 0), k_max, len(grid.band)), np.nan)
        for c in range(1, g if k_max else 1):
            for k in range(1, k_max + 1):
                if c - k < 0 or c + k > g:
                    break
                a = np.eye(3)
                for j in range(c - k, c + k):
                    a = a @ warps[j]
                pairs[c - 1, k - 1] = compensated_correlations(f[c - k], f[c + k], a[:2], grid)
        rho2 = pairs[:, 0] if k_max else np.zeros((0, len(grid.band)))
        floor = np.ones(len(grid.band))
        if self.noise_floor and g > 1:
            two = rho2 if k_max else np.stack([compensated_correlations(f[i], f[i + 2], (warps[i] @ warps[i + 1])[:2],
                                                                        grid) for i in range(g - 1)])
            floor = correlation_floor(rho, two)
            rho, rho2, pairs = (np.minimum(r / floor, 1.0) for r in (rho, rho2, pairs))
        return {"inplane": reg["params"], "rho": smooth_gaps(rho, self.smooth_gaps), "rho2": rho2, "pairs": pairs,
                "grid": grid, "failed": reg["failed"], "floor": floor}

    def _distances(self, rho, grid: PatchGrid, curves=None):
        """(distance mm, calibrated error variance mm^2) of every patch of one or more gaps."""
        d = np.full(np.shape(rho), np.nan)
        v = np.full(np.shape(rho), np.nan)
        for k, curve in enumerate(self.curves if curves is None else curves):
            sel = grid.band == k
            d[..., sel], v[..., sel] = curve.debiased(rho[..., sel])
        return d, v

    def _out_of_plane(self, d, v, grid: PatchGrid, sign: float):
        """(tz, ax, ay) and their std (3,) for one gap, or None without 3 usable patches."""
        ok = np.isfinite(d) & np.isfinite(v)
        if ok.sum() < 3:
            return None
        coef, cov = fit_plane_map(sign * d[ok], grid.centre_mm[ok, 0], grid.centre_mm[ok, 1], v[ok],
                                  self.prior_mean, self.prior_cov)
        tz, ax, ay = plane_to_params(coef)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0)) * np.array([1.0, 180 / math.pi, 180 / math.pi])
        return np.array([tz, ax, ay]), std[[0, 2, 1]]

    def _gap_distances(self, meas):
        """(distance mm, error variance mm^2), (T-1, P), of every gap's patches."""
        return self._distances(meas["rho"], meas["grid"])

    def _estimate(self, meas):
        n = meas["rho"].shape[0]
        out = np.zeros((n, 6))
        raw_std = np.zeros((n, 3))
        blind = []
        out[:, [0, 1, 5]] = meas["inplane"]
        d, v = self._gap_distances(meas)
        signs = self._signs(d, meas)
        for i in range(n):
            r = self._out_of_plane(d[i], v[i], meas["grid"], signs[i])
            if r is None:
                out[i, 2:5] = self.fallback[2:5]
                raw_std[i] = np.nan
                blind.append(i)
            else:
                out[i, 2:5], raw_std[i] = r
        return out, raw_std, blind, signs

    def _signs(self, d, meas) -> np.ndarray:
        """(T-1,) elevational direction of every gap: the calibration's, or with reversal
        detection the calibration's except where frames two apart show the probe going back."""
        n = d.shape[0]
        if not (self.detect_reversals and self.skip_curves and n > 1 and len(meas["rho2"]) == n - 1):
            return np.full(n, self.sign)
        dd, vv = self._distances(meas["pairs"], meas["grid"], self.skip_curves)
        reach = min(float(c.dist_mm[-1]) for c in self.skip_curves)  # the calibrated range of frames two apart
        on, back = turn_costs(d, dd, vv, max_mm=reach)
        return self.sign * reversal_signs(on, back, penalty=self.reversal_penalty, back_cost=self.back_cost)

    # -- protocol ----------------------------------------------------------------------------
    def fit(self, train_sweeps, *, measured=None) -> "HybridEstimator":
        """Calibrate the per-depth curves, the sign, the prior and the uncertainty on tracked
        sweeps (any iterable; each is read once). ``measured``: the sweeps' :meth:`measure`
        results in the same order, when they are at hand (a leave-one-out reuses them)."""
        kept = []  # (true params (T-1, 6), measurements, elevation z (T-1, P), plane coefficients (T-1, 3),
        #           elevation z2 (T-2, P) of the frames two apart)
        measured = iter(measured) if measured is not None else None
        for s in train_sweeps:
            p = training_params(s)
            meas = next(measured) if measured is not None else self.measure(s.with_(poses=None))
            g = meas["grid"]
            mot = np.asarray(s.poses, float)
            rel = np.linalg.inv(mot[:-1]) @ mot[1:]
            pts = np.concatenate([g.centre_mm, np.zeros((len(g.band), 1)), np.ones((len(g.band), 1))], 1)
            z = np.einsum("tj,pj->tp", rel[:, 2, :], pts)  # elevation of b's patch centres in a's frame
            rel2 = np.linalg.inv(mot[:-2]) @ mot[2:]
            z2 = np.einsum("tj,pj->tp", rel2[:, 2, :], pts)  # frames two apart
            kept.append((p, meas, z, rel[:, 2, [3, 0, 1]], z2))
        if not kept:
            raise no_sweeps_error()
        self._fit_motion([k[0] for k in kept], [k[3] for k in kept], [k[2].mean(1) for k in kept])
        band_data = []
        for k in range(self.n_depths):
            rho = np.concatenate([m["rho"][:, m["grid"].band == k].ravel() for _, m, _, _, _ in kept])
            z = np.concatenate([zz[:, m["grid"].band == k].ravel() for _, m, zz, _, _ in kept])
            rho2 = np.concatenate([m["rho2"][:, m["grid"].band == k].ravel() for _, m, _, _, _ in kept])
            z2 = np.concatenate([zz[:, m["grid"].band == k].ravel() for _, m, _, _, zz in kept])
            band_data.append((rho, z, rho2, z2))
        everything = DepthCurve.fit(np.concatenate([b[0] for b in band_data]), np.concatenate([b[1] for b in band_data]))
        if everything is None:
            raise DC2Error("cannot calibrate the decorrelation curves: the calibration sweeps give fewer than 20 "
                           "usable patch correlations (frames flat, or too few gaps)")
        self.curves = [self._curve(b[0], b[1], everything, band_data, 0) for b in band_data]
        self.skip_curves = []
        if self.detect_reversals:
            skip_all = DepthCurve.fit(np.concatenate([b[2] for b in band_data]), np.concatenate([b[3] for b in band_data]))
            if skip_all is not None:
                self.skip_curves = [self._curve(b[2], b[3], skip_all, band_data, 2) for b in band_data]
        self._fit_uncertainty([k[0] for k in kept], [k[1] for k in kept])  # on the calibration sweeps themselves
        return self

    def _fit_motion(self, params, coefs, centre_z) -> None:
        """The fallback, spread, plane prior and sign from the tracked motion of the fitting sweeps:
        per sweep its (T-1, 6) ``params``, (T-1, 3) plane coefficients (tz, R[2,0], R[2,1]) and
        (T-1,) mean elevation of the patch centres."""
        allp = np.concatenate(params)
        self.fallback, self.spread = allp.mean(0).tolist(), allp.std(0).tolist()
        coefs = np.concatenate(coefs)
        self.prior_mean = coefs.mean(0).tolist()
        self.prior_cov = (np.cov(coefs.T) + np.diag([1e-4, 1e-8, 1e-8])).tolist() if len(coefs) > 3 else \
            np.diag([1.0, 1e-2, 1e-2]).tolist()
        centre_z = np.concatenate(centre_z)
        self.sign = 1.0 if centre_z.mean() >= 0 else -1.0
        self.sign_agreement = float(np.mean(np.sign(centre_z) == self.sign))

    def _fit_uncertainty(self, params, measured) -> None:
        """``inplane_rms`` and ``plane_scale`` from the estimates of sweeps with true ``params``
        (their :meth:`measure` results ``measured``)."""
        err_in, norm_out = [], []
        for p, meas in zip(params, measured):
            est, raw_std, _, _ = self._estimate(meas)
            err_in.append(est[:, [0, 1, 5]] - p[:, [0, 1, 5]])
            ok = np.isfinite(raw_std).all(1)
            norm_out.append((est[ok][:, 2:5] - p[ok][:, 2:5]) / np.maximum(raw_std[ok], 1e-9))
        self.inplane_rms = np.sqrt(np.mean(np.concatenate(err_in) ** 2, 0)).tolist()
        nz = np.concatenate(norm_out)
        self.plane_scale = (np.sqrt(np.mean(nz ** 2, 0)) if len(nz) else np.ones(3)).tolist()

    def _curve(self, rho, z, everything, band_data, col) -> DepthCurve:
        """One depth row's curve and its error calibration (the all-rows curve where a row has too little data)."""
        c = DepthCurve.fit(rho, z) or DepthCurve(**{**everything.to_dict(), "err_dist_mm": [], "err_mean_mm": [],
                                                    "err_var": []})
        c.set_errors(rho, z, debias=self.debias)
        if not c.err_var:
            c.set_errors(np.concatenate([b[col] for b in band_data]), np.concatenate([b[col + 1] for b in band_data]),
                         debias=self.debias)
        return c

    def predict(self, sweep, *, progress=None, measured=None) -> MotionEstimate:
        """Motion of every gap [mm, deg] with its per-gap std (see the module docstring);
        ``measured``: this sweep's :meth:`measure`, when it is at hand."""
        if not self.curves:
            raise DC2Error("HybridEstimator.predict called before fit (or load)")
        meas = measured if measured is not None else self.measure(sweep, progress=progress)
        return self._motion_estimate(meas, sweep)

    #: whose motion a gap without usable patches gets (the warning's words)
    _fallback_from = "calibration sweeps'"

    def _motion_estimate(self, meas, sweep, **details) -> MotionEstimate:
        """The :class:`MotionEstimate` of measurements ``meas`` of ``sweep`` (``details`` added)."""
        out, raw_std, blind, signs = self._estimate(meas)
        std = np.zeros_like(out)
        std[:, [0, 1, 5]] = self.inplane_rms
        std[:, 2:5] = raw_std * np.asarray(self.plane_scale)
        std[blind, 2:5] = self.spread[2:5]  # no information: the fitting motion's own spread
        warnings = registration_warnings(meas["failed"], len(out))
        if blind:
            warnings.append(f"{self.kind}: {len(blind)} of {len(out)} gaps had fewer than 3 usable patches; their "
                            f"out-of-plane motion is the {self._fallback_from} mean")
        turns = (np.nonzero(np.diff(signs) != 0)[0] + 1).tolist()
        if turns:
            warnings.append(f"{self.kind}: the elevational direction changes {len(turns)} time(s) (at gaps "
                            f"{turns[:10]}{' ...' if len(turns) > 10 else ''}), found from the frames on either side "
                            "of each turn")
        warnings += self._probe_warnings(sweep)
        return motion_estimate(out, std=std, warnings=warnings,
                               details={"gaps_without_elevation": blind, "gaps_not_converged": meas["failed"],
                                        "patch_correlation": meas["rho"], "elevation_sign": signs,
                                        "correlation_floor": meas.get("floor"),
                                        "turns": turns, **details})

    def _probe_warnings(self, sweep) -> list[str]:
        cal = self.provenance.get("pixel_spacing_mm")
        rng = self.provenance.get("pixel_spacing_mm_range")  # fitted on several (dc2 evaluate --allow-mixed-settings)
        if not cal and rng and len(rng) == 2:
            from ..trust import outside_range

            sp = [float(v) for v in sweep.spacing]
            if outside_range(sp, float(rng[0]), float(rng[1])):
                return [f"hybrid: pixel spacing {[round(v, 4) for v in sp]} mm is outside the training range "
                        f"[{float(rng[0]):.4g}, {float(rng[1]):.4g}] mm of the sweeps it was fitted on: the "
                        "decorrelation curves belong to other probe or depth settings, and the out-of-plane motion "
                        "may be biased"]
            return []
        if not cal:
            return []
        if not np.allclose(sweep.spacing, cal, rtol=0.05):
            return [f"hybrid: this sweep's pixel spacing {tuple(round(float(v), 4) for v in sweep.spacing)} mm differs "
                    f"from the calibration's {tuple(cal)} mm: the decorrelation curves belong to another probe or "
                    "depth setting, and the out-of-plane motion may be biased"]
        return []

    def describe(self) -> dict:
        d = self.to_dict()
        return {k: d[k] for k in ("kind", "n_depths", "n_lateral", "patch_mm", "noise_floor", "sign", "sign_agreement",
                                  "provenance")}

    def to_dict(self) -> dict:
        return {"kind": self.kind, "registration": self.registration.to_dict(), "n_depths": self.n_depths,
                "n_lateral": self.n_lateral, "patch_mm": self.patch_mm, "smooth_gaps": self.smooth_gaps,
                "debias": self.debias, "detect_reversals": self.detect_reversals, "noise_floor": self.noise_floor,
                "reversal_penalty": self.reversal_penalty, "back_cost": self.back_cost, "turn_frames": self.turn_frames,
                "skip_curves": [c.to_dict() for c in self.skip_curves],
                "curves": [c.to_dict() for c in self.curves], "sign": self.sign, "sign_agreement": self.sign_agreement,
                "prior_mean": list(self.prior_mean), "prior_cov": [list(r) for r in self.prior_cov], "fallback": list(self.fallback),
                "spread": list(self.spread),
                "inplane_rms": list(self.inplane_rms), "plane_scale": list(self.plane_scale),
                "provenance": self.provenance}

    @classmethod
    def from_dict(cls, d: dict) -> "HybridEstimator":
        keys = ("n_depths", "n_lateral", "patch_mm", "smooth_gaps", "curves", "sign", "sign_agreement", "prior_mean",
                "prior_cov", "fallback", "spread", "inplane_rms", "plane_scale")
        missing = [k for k in keys if k not in d]
        if missing:
            raise DC2Error(f"a hybrid model needs the keys {keys}, missing {missing}")
        m = cls(registration=RegistrationConfig.from_dict(d.get("registration")), provenance=dict(d.get("provenance") or {}),
                debias=bool(d.get("debias", False)), detect_reversals=bool(d.get("detect_reversals", False)),
                noise_floor=bool(d.get("noise_floor", False)),
                reversal_penalty=float(d.get("reversal_penalty", 10.0)), back_cost=float(d.get("back_cost", 0.3)),
                turn_frames=int(d.get("turn_frames", 4)),
                skip_curves=list(d.get("skip_curves", [])),
                **{k: d[k] for k in keys})
        if len(m.curves) != m.n_depths:
            raise DC2Error(f"a hybrid model needs {m.n_depths} depth curves, got {len(m.curves)}")
        return m

    def save(self, path):
        return save_json(self.to_dict(), path)

