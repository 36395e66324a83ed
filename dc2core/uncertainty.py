"""How far to trust an estimated trajectory: a calibrated drift band for any motion estimator.

Model
-----
An estimator's error on gap ``t`` of a sweep is modelled per DOF as a *sweep-wide bias* plus
*per-gap noise* ``e_t`` (std ``noise_std``): ``params_true = params_est - b - s * params_est_t -
e_t``. The bias has an *additive* part ``b`` (mm or degrees per gap, std ``bias_std``) and a
*relative* part, a per-sweep *scale error* ``s`` (dimensionless, std ``scale_std``) on the
estimated motion: a sensorless estimator under- or over-reads the elevational speed and the tilt
by some fraction, so that part of the drift grows with how far the sweep moved, not with how many
frames it has. Either part, drawn once per sweep, grows linearly along the sweep, while the
independent noise grows only as its square root; a band that knew only per-gap noise would be too
narrow on long sweeps and too wide on short ones.

Propagation (:func:`propagate`) draws ``n_samples`` error realisations, integrates each perturbed
motion along the sweep (the first frames aligned) and measures, per frame, the spread (mm) of
the frame's centre and of its four corners, and, for the last frame, the distribution of the
distance between the estimated and the perturbed centre: its 90th percentile ``r`` (the model's
p90), scaled by the band factor ``k = q (r_ref / r) ** tempering``, is ``final_drift_mm_p90``;
every per-frame figure is scaled by the same ``k``.

Calibration (:func:`fit_drift_model`) on tracked sweeps the estimator never saw: per DOF, each
sweep's mean error ``m_i`` is modelled as ``N(0, bias_std**2 + scale_std**2 * u_i**2)``, ``u_i`` its
mean *estimated* motion per gap (what the propagation knows of a new sweep), and the two stds are
the maximum-likelihood fit over the sweeps (the additive part keeps what the relative part does not
explain). For a DOF the sweeps do not move in, the estimate is its own error and the fit calls it
relative (``scale_std`` near 1: "as large as what was read"), which stays right for such sweeps and
is conservative for one that does move. ``noise_std`` is the spread of the per-gap error around
each sweep's mean. ``q`` is read from the conformal scores
``true final drift / (r ** (1 - tempering) * r_ref ** tempering)`` of the calibration sweeps
(``r_ref``: their median model p90) by :func:`conformal_quantile`, so that the *expected* coverage
of a new sweep exchangeable with the calibration ones is 90 %: the order statistic at rank
``0.9 (n + 1)``, interpolated. Below :data:`MIN_CONFORMAL_SWEEPS` (9) that rank lies beyond the
largest score, and the band is the fitted error model's own p90 (``q = 1``, untempered). (Bands
fitted before 2026-12-24 read the plain 90 % quantile, rank ``0.9 n + 0.1``: an expected coverage
of ``(0.9 n + 0.1) / (n + 1)``, 87 % for 30 sweeps, about 75 % for 4.) ``tempering`` (0.5 when
fitted here from 9 sweeps on, 0 in files written before it existed: the plain ``q r``) keeps
only the square root of the model's sweep-to-sweep variation of ``r``: on the benchmark's
calibration sweeps (docs/uncertainty.md) the true drift did not follow that variation, and the
tempered score gave a narrower band at the same leave-one-out coverage.
The band is only as good as that exchangeability: a probe, depth or motion unlike the
calibration sweeps is not covered, and the report says so through its other trust reasons.

Files: a model's drift model lives beside it as ``<model stem>.uncertainty.json`` (the bundled
model's ships in ``dc2core/weights/``) or inside a fitted ``.json`` estimator under
``"uncertainty"``; ``dc2 evaluate`` writes ``uncertainty.json`` fitted on the split it evaluated.
A band holds for frames like its calibration sweeps': a side file may hold one band per frame
geometry (``{"kind": "drift-models", "bands": [...]}``), and the one for a sweep's pixel size is
used (:func:`select_band`; the default estimator's has bands for 240 x 320 and 480 x 640 frames).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import DC2Error, FileFormatError
from .trust import outside_range

__all__ = ["DriftModel", "TrajectoryUncertainty", "fit_drift_model", "propagate", "find_drift_model",
           "load_drift_models", "save_drift_models", "select_band", "merge_bands",
           "conformal_quantile", "uninformed_band_ratio", "effective_dimension", "COVERAGE", "MIN_CONFORMAL_SWEEPS",
           "N_SAMPLES", "TEMPERING"]

#: The band's nominal coverage (the p90 of the final drift).
COVERAGE = 0.9
#: Monte-Carlo draws per propagation (the p90 is then within about 2 % of its limit).
N_SAMPLES = 400
#: The conformal score's tempering of the model's sweep-to-sweep variation (chosen by a
#: leave-one-out over the benchmark's calibration sweeps, docs/uncertainty.md).
TEMPERING = 0.5


@dataclass(frozen=True)
class DriftModel:
    """A motion estimator's calibrated error model (see the module docstring).

    Attributes:
        bias_std: (6,) per-DOF std of the sweep-wide additive bias, mm and degrees per gap.
        noise_std: (6,) per-DOF std of the per-gap noise, mm and degrees.
        conformal_factor: q, the scale that makes the band cover 90 % of calibration sweeps.
        n_sweeps: calibration sweeps.
        calibrated_on: where they came from (dataset, split), for the report.
        coverage_on_calibration: fraction of calibration sweeps whose true final drift lies below
            the band (about 0.9 by construction).
        scale_std: (6,) per-DOF std of the per-sweep relative (scale) error of the estimated
            motion, dimensionless (0: the additive model of files written before it).
        tempering: the conformal score's exponent on ``r_ref / r``, in [0, 1] (0: the band is
            ``q r``, as in files written before it).
        reference_p90_mm: ``r_ref``, the calibration sweeps' median model p90, mm (> 0 when
            ``tempering`` is).
    """

    bias_std: tuple
    noise_std: tuple
    conformal_factor: float = 1.0
    n_sweeps: int = 0
    calibrated_on: str = ""
    coverage_on_calibration: float | None = None
    extra: dict = field(default_factory=dict)
    scale_std: tuple = (0.0,) * 6
    tempering: float = 0.0
    reference_p90_mm: float = 0.0

    def __post_init__(self):
        for name in ("bias_std", "noise_std", "scale_std"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (6,) or not (np.isfinite(v).all() and (v >= 0).all()):
                raise DC2Error(f"{name} must be 6 finite values >= 0 (mm, mm, mm, deg, deg, deg), got {v.tolist()}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        if not (math.isfinite(self.conformal_factor) and self.conformal_factor > 0):
            raise DC2Error(f"conformal_factor must be > 0, got {self.conformal_factor!r}")
        if not 0 <= self.tempering <= 1:
            raise DC2Error(f"tempering must be in [0, 1], got {self.tempering!r}")
        if not (math.isfinite(self.reference_p90_mm) and self.reference_p90_mm >= 0) or (
                self.tempering > 0 and self.reference_p90_mm <= 0):
            raise DC2Error(f"reference_p90_mm must be >= 0 (> 0 with tempering {self.tempering}), "
                           f"got {self.reference_p90_mm!r}")

    def band_factor(self, model_p90_mm: float) -> float:
        """k, the scale from the model's p90 ``r`` (mm) to the band: ``q (r_ref / r) ** tempering``."""
        if self.tempering == 0 or model_p90_mm <= 0:
            return self.conformal_factor
        return self.conformal_factor * (self.reference_p90_mm / model_p90_mm) ** self.tempering

    def geometry_warning(self, spacing) -> str | None:
        """Why the band may not hold on a sweep of this pixel spacing (mm), or None: the pixel
        spacing lies outside that of the calibration sweeps (``extra["pixel_spacing_mm_range"]``,
        recorded by :func:`fit_drift_model` from 2026-12-24 on; with the margins of the motion
        models' own checks, 0.8x the smallest and 1.25x the largest). Measured: the default's band,
        calibrated on 240 x 320 sweeps (0.31-0.50 mm pixels), covered 16 of 20 sweeps of 480 x 640
        (0.15-0.26 mm) at 1.35x their mean drift (docs/uncertainty.md)."""
        rng = (self.extra or {}).get("pixel_spacing_mm_range")
        if not rng or len(rng) != 2:
            return None
        lo, hi = float(rng[0]), float(rng[1])
        sp = [float(v) for v in np.ravel(spacing)]
        if outside_range(sp, lo, hi):
            return (f"drift band calibrated on sweeps of {lo:.3g}-{hi:.3g} mm pixels, this sweep's are "
                    f"{'-'.join(f'{v:.3g}' for v in sorted(set(sp)))} mm: the band may not hold")
        return None

    def sweep_bias_std(self, params) -> np.ndarray:
        """(6,) the std of a sweep's mean error per gap under the model, for the estimated motion
        ``params`` (T-1, 6): ``sqrt(bias_std**2 + scale_std**2 * mean(params)**2)``."""
        mu = np.asarray(params, dtype=np.float64).mean(axis=0)
        return np.sqrt(np.square(self.bias_std) + np.square(self.scale_std) * mu ** 2)

    def to_dict(self) -> dict:
        return {"kind": "drift-model", **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict, *, path=None) -> "DriftModel":
        if not isinstance(d, dict) or d.get("kind") != "drift-model":
            raise FileFormatError("expected a drift model ({\"kind\": \"drift-model\", ...})", path=path)
        keys = {"bias_std", "noise_std", "conformal_factor", "n_sweeps", "calibrated_on",
                "coverage_on_calibration", "extra", "scale_std", "tempering", "reference_p90_mm"}
        try:
            return cls(**{k: v for k, v in d.items() if k in keys})
        except (TypeError, DC2Error) as e:
            raise FileFormatError(f"invalid drift model: {e}", path=path) from e

    def save(self, path) -> Path:
        from .estimators.base import save_json

        return save_json(self.to_dict(), path)

    @classmethod
    def load(cls, path) -> "DriftModel":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise FileFormatError(f"cannot read a drift model: {e}", path=p) from e
        return cls.from_dict(d, path=p)


@dataclass(frozen=True)
class TrajectoryUncertainty:
    """What :func:`propagate` returns.

    Attributes:
        centre_std_mm: (T,) RMS distance of the frame centre from its estimated position, mm.
        corner_std_mm: (T,) the same, mean over the frame's four corners.
        centre_p90_mm: (T,) calibrated 90th percentile of that distance: the radius of the
            trajectory's 90 % tube (its last value is ``final_drift_mm_p90``; every frame is scaled
            by the last frame's band factor).
        final_drift_mm_p90: calibrated 90th percentile of the last frame centre's drift, mm.
        final_drift_mm_p50: its median (same scaling), mm.
        sweep_length_mm_interval: (p5, p95) of the frame centre's path length, mm.
        length_ratio_interval: (p5, p95) of sampled / estimated path length (scales volumes).
    """

    centre_std_mm: np.ndarray
    corner_std_mm: np.ndarray
    centre_p90_mm: np.ndarray
    final_drift_mm_p90: float
    final_drift_mm_p50: float
    sweep_length_mm_interval: tuple
    length_ratio_interval: tuple


def _frame_points(frame_shape, spacing) -> np.ndarray:
    """(5, 4) homogeneous image-frame points: the centre, then the four corners (mm)."""
    h, w = frame_shape
    sx, sy = spacing
    xs, ys = np.array([(w - 1) / 2, 0, w - 1, 0, w - 1]) * sx, np.array([(h - 1) / 2, 0, 0, h - 1, h - 1]) * sy
    return np.stack([xs, ys, np.zeros(5), np.ones(5)], axis=1)


def _sample_paths(params, model: DriftModel, pts, n_samples: int, seed: int) -> np.ndarray:
    """(S, T, P, 3): the points ``pts`` of every frame under S perturbed trajectories."""
    from .geometry import params_to_matrix

    p = np.asarray(params, dtype=np.float64)
    rng = np.random.default_rng(seed)
    g = p.shape[0]
    bias = rng.normal(size=(n_samples, 1, 6)) * np.asarray(model.bias_std)
    noise = rng.normal(size=(n_samples, g, 6)) * np.asarray(model.noise_std)
    scale = rng.normal(size=(n_samples, 1, 6)) * np.asarray(model.scale_std)  # drawn last: old bands replay
    mats = params_to_matrix(p[None] * (1 + scale) + bias + noise)  # (S, G, 4, 4)
    poses = np.empty((n_samples, g + 1, 4, 4))
    poses[:, 0] = np.eye(4)
    for t in range(g):  # F_(t+1) = F_t @ M_t
        poses[:, t + 1] = poses[:, t] @ mats[:, t]
    return np.einsum("stij,pj->stpi", poses[..., :3, :], pts)


def propagate(params, model: DriftModel, *, frame_shape, spacing, n_samples: int = N_SAMPLES,
              seed: int = 0) -> TrajectoryUncertainty:
    """Per-frame position spread and the calibrated final-drift band of an estimated motion.

    Args:
        params: (T-1, 6) estimated inter-frame motion, mm and degrees.
        model: the estimator's :class:`DriftModel`.
        frame_shape: (H, W) pixels; spacing: (sx, sy) mm.
        n_samples: Monte-Carlo draws; seed: their seed (the band is reproducible).
    """
    from .geometry import integrate

    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 6 or p.shape[0] < 1:
        raise DC2Error(f"motion must be (T-1, 6) with T >= 2, got shape {p.shape}")
    pts = _frame_points(frame_shape, spacing)
    est = integrate(p)
    nominal = np.einsum("tij,pj->tpi", est[:, :3, :], pts)  # (T, P, 3)
    sampled = _sample_paths(p, model, pts, n_samples, seed)  # (S, T, P, 3)
    dist = np.linalg.norm(sampled - nominal[None], axis=-1)  # (S, T, P)
    centre_rms = np.sqrt((dist[..., 0] ** 2).mean(axis=0))
    corner_rms = np.sqrt((dist[..., 1:] ** 2).mean(axis=0)).mean(axis=-1)
    final = dist[:, -1, 0]
    raw = np.percentile(dist[..., 0], 100 * COVERAGE, axis=0)
    q = model.band_factor(float(raw[-1]))
    tube = q * raw
    lengths = np.linalg.norm(np.diff(sampled[:, :, 0], axis=1), axis=-1).sum(axis=1)  # (S,)
    nominal_length = float(np.linalg.norm(np.diff(nominal[:, 0], axis=0), axis=-1).sum())
    lo, hi = np.percentile(lengths, [5, 95])
    ratio = (lo / nominal_length, hi / nominal_length) if nominal_length > 0 else (float("nan"), float("nan"))
    return TrajectoryUncertainty(
        centre_std_mm=q * centre_rms, corner_std_mm=q * corner_rms, centre_p90_mm=tube,
        final_drift_mm_p90=float(tube[-1]),
        final_drift_mm_p50=float(q * np.percentile(final, 50)),
        sweep_length_mm_interval=(float(lo), float(hi)), length_ratio_interval=tuple(float(r) for r in ratio))


def _final_centre_vector(true_params, est_params, frame_shape, spacing) -> np.ndarray:
    """(3,) true minus estimated centre of the last frame (mm, the first frames aligned: in the
    first frame's image axes)."""
    from .geometry import integrate

    c = _frame_points(frame_shape, spacing)[0]
    return (integrate(true_params)[-1] - integrate(est_params)[-1])[:3] @ c


def _final_centre_drift(true_params, est_params, frame_shape, spacing) -> float:
    return float(np.linalg.norm(_final_centre_vector(true_params, est_params, frame_shape, spacing)))


#: Fewest calibration sweeps for the conformal factor: below, rank ``0.9 (n + 1)`` lies beyond
#: the largest score, and the band is the fitted error model's own p90 (``q = 1``, untempered).
MIN_CONFORMAL_SWEEPS = 9


def conformal_quantile(scores, coverage: float = COVERAGE) -> float:
    """The factor ``q`` under which a new score, exchangeable with ``scores``, falls with
    probability ``coverage`` (in expectation over the calibration draw).

    Of n exchangeable scores the k-th smallest lies above a new one with probability
    ``k / (n + 1)``, so ``q`` is read at rank ``coverage (n + 1)``, interpolated between the order
    statistics around it.

    Raises:
        DC2Error: a score that is not finite and >= 0, a coverage outside (0, 1), or too few
            scores for that rank (fewer than ``coverage / (1 - coverage)``: 9 for 90 %).
    """
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    n = len(s)
    if not (np.isfinite(s).all() and (s >= 0).all()):
        raise DC2Error(f"conformal scores must be finite and >= 0, got {s.tolist()}")
    if not 0 < coverage < 1:
        raise DC2Error(f"coverage must be in (0, 1), got {coverage!r}")
    k = coverage * (n + 1)  # the 1-based rank
    if k > n + 1e-9:
        raise DC2Error(f"a {100 * coverage:g} % conformal factor needs at least "
                       f"{math.ceil(coverage / (1 - coverage) - 1e-9)} scores, got {n}")
    lo = max(int(math.floor(k + 1e-9)), 1)
    hi = min(lo + 1, n)
    return float(s[lo - 1] + (k - lo) * (s[hi - 1] - s[lo - 1]))


def effective_dimension(vectors) -> float:
    """How many directions a set of (N, D) drift vectors spreads over: the participation ratio
    ``(sum l)^2 / sum l^2`` of the eigenvalues ``l`` of their second-moment matrix (about zero: a
    band measures the distance from the estimate). 1 when every drift lies along one line, D when
    they are isotropic."""
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim != 2 or len(v) < 1 or not np.isfinite(v).all():
        raise DC2Error(f"drift vectors must be a finite (N, D) array, got shape {v.shape}")
    lam = np.clip(np.linalg.eigvalsh(v.T @ v / len(v)), 0.0, None)
    return float(lam.sum() ** 2 / (lam ** 2).sum()) if lam.sum() > 0 else float("nan")


def uninformed_band_ratio(n_sweeps: float, dims: float = 1.0, coverage: float = COVERAGE) -> float:
    """Mean band over mean true final drift of a band that does not tell sweeps apart, when the
    drift vectors are zero-mean isotropic Gaussian in ``dims`` dimensions (an
    :func:`effective_dimension`: fractional is allowed) of unknown spread, learnt from ``n_sweeps``
    calibration sweeps (``math.inf``: known), and the band covers a new sweep with probability
    ``coverage`` in expectation over the calibration draw.

    That band is the Gaussian predictive bound ``r sqrt(F_coverage(dims, n dims))``, ``r`` the
    root mean square of the calibration drifts: ``|e_new|^2 / r^2`` is F-distributed. Under that
    model it is the p90 / drift a band reaches without a per-sweep signal of its error: 2.06 for
    drifts along one direction with the spread known, 2.51 when 4 sweeps must tell it; 1.57 for
    isotropic drifts in 3 dimensions (docs/uncertainty.md). Drifts with a common bias have a more
    concentrated length, and a band can then do better.
    """
    from scipy import special, stats

    m = float(dims)
    if not (m > 0 and math.isfinite(m)) or not n_sweeps >= 1 or not 0 < coverage < 1:
        raise DC2Error(f"need dims > 0, n_sweeps >= 1 and coverage in (0, 1), got {dims!r}, {n_sweeps!r}, {coverage!r}")
    mean_abs = math.sqrt(2.0) * math.exp(special.gammaln((m + 1) / 2) - special.gammaln(m / 2))  # E|e| / sigma
    if math.isinf(n_sweeps):
        return math.sqrt(stats.chi2.ppf(coverage, m)) / mean_abs
    nm = float(n_sweeps) * m
    mean_r = math.sqrt(2.0 / n_sweeps) * math.exp(special.gammaln((nm + 1) / 2) - special.gammaln(nm / 2))
    return math.sqrt(stats.f.ppf(coverage, m, nm)) * mean_r / mean_abs


def _fit_bias(means, motion) -> tuple:
    """Per DOF, the maximum-likelihood (bias_std, scale_std) of sweep mean errors ``means`` (n, 6)
    modelled as N(0, bias_std**2 + scale_std**2 * motion**2), ``motion`` (n, 6) the sweeps' mean
    estimated motion per gap: profiled over the relative share ``w`` of the variance (a grid of 101)."""
    add, rel = np.zeros(6), np.zeros(6)
    for d in range(6):
        m2, u2 = means[:, d] ** 2, motion[:, d] ** 2
        if not m2.any():
            continue
        u2_mean = u2.mean()
        best = None
        for w in np.linspace(0.0, 1.0, 101) if u2_mean > 0 else [0.0]:
            c = np.maximum((1 - w) + w * u2 / (u2_mean or 1.0), 1e-6)  # v_i = sigma2 * c_i
            sigma2 = float((m2 / c).mean())
            nll = float(np.log(sigma2 * c).sum())
            if best is None or nll < best[0] - 1e-12:
                best = (nll, w, sigma2)
        _, w, sigma2 = best
        add[d] = math.sqrt(sigma2 * (1 - w))
        rel[d] = math.sqrt(sigma2 * w / u2_mean) if w > 0 else 0.0
    return add, rel


def fit_drift_model(cases, *, calibrated_on: str = "", n_samples: int = N_SAMPLES, relative: bool = True,
                    tempering: float = TEMPERING) -> DriftModel:
    """Calibrate a :class:`DriftModel` on tracked sweeps the estimator did not train on.

    Args:
        cases: iterable of (true_params (T-1, 6), est_params (T-1, 6), frame_shape (H, W),
            spacing (sx, sy)) per sweep.
        calibrated_on: a description for reports (dataset and split).
        relative: fit the relative (scale) part of the bias; False: the additive bias alone.
        tempering: the conformal score's exponent (0: the plain split-conformal ``q r``); with
            fewer than :data:`MIN_CONFORMAL_SWEEPS` cases there is no conformal factor (``q = 1``)
            and no tempering.

    Raises:
        DC2Error: fewer than 3 sweeps (no spread to measure), or a tempering outside [0, 1].
    """
    cases = [(np.asarray(t, float), np.asarray(e, float), tuple(s), tuple(sp)) for t, e, s, sp in cases]
    if len(cases) < 3:
        raise DC2Error(f"calibrating a drift band needs at least 3 tracked sweeps, got {len(cases)}")
    if not 0 <= tempering <= 1:
        raise DC2Error(f"tempering must be in [0, 1], got {tempering!r}")
    means = np.array([(e - t).mean(axis=0) for t, e, _, _ in cases])  # (n, 6) per-sweep bias
    motion = np.array([e.mean(axis=0) for _, e, _, _ in cases])  # (n, 6) mean estimated motion
    resid = np.concatenate([(e - t) - m for (t, e, _, _), m in zip(cases, means)])
    add, rel = _fit_bias(means, motion) if relative else (np.sqrt((means ** 2).mean(axis=0)), np.zeros(6))
    base = DriftModel(bias_std=add, noise_std=resid.std(axis=0), scale_std=rel)
    raw = np.array([propagate(e, base, frame_shape=shape, spacing=sp, n_samples=n_samples).final_drift_mm_p90
                    for _, e, shape, sp in cases])  # the model's p90 (q = 1, untempered)
    drift = np.array([_final_centre_drift(t, e, shape, sp) for t, e, shape, sp in cases])
    if len(cases) < MIN_CONFORMAL_SWEEPS:  # too few for the conformal rank: the model's own p90
        tempering = 0.0
    ref = float(np.median(raw)) if tempering > 0 else 0.0
    if tempering > 0 and ref <= 0:  # a perfect estimator: nothing to temper
        tempering, ref = 0.0, 0.0
    norm = np.maximum(raw, 1e-9) ** (1 - tempering) * (ref ** tempering if tempering > 0 else 1.0)
    scores = drift / np.maximum(norm, 1e-9)
    # a new sweep lies below the band with probability 0.9 (conformal), or by the model's word (few sweeps)
    q = conformal_quantile(scores, COVERAGE) if len(cases) >= MIN_CONFORMAL_SWEEPS else 1.0
    covered = float(np.mean(scores <= q + 1e-12))
    spacing = [float(v) for _, _, _, sp in cases for v in sp]
    return DriftModel(bias_std=base.bias_std, noise_std=base.noise_std, scale_std=base.scale_std,
                      conformal_factor=max(q, 1e-6), n_sweeps=len(cases), calibrated_on=calibrated_on,
                      coverage_on_calibration=covered, tempering=float(tempering), reference_p90_mm=ref,
                      extra={"pixel_spacing_mm_range": [min(spacing), max(spacing)]})


#: ``DriftModel.extra`` key of a band calibrated for sweeps whose angle was given (``--sweep-angle``,
#: ``--orientation-sensor``), and the key of the angle error it was calibrated with (std, degrees).
ANGLE_GIVEN, ANGLE_ERROR = "sweep_angle_given", "angle_error_std_deg"


def angle_given(m: DriftModel) -> bool:
    """True for a band calibrated for sweeps whose angle was given (:func:`known_angle_cases`);
    False for None (no band)."""
    return m is not None and bool((m.extra or {}).get(ANGLE_GIVEN))


def known_angle_cases(cases, error_std_deg: float, *, seed: int = 0) -> list:
    """Calibration cases (as :func:`fit_drift_model` takes them) for sweeps whose angle is given:
    each estimate's tilt scaled as ``dc2 reconstruct --sweep-angle`` scales it
    (:func:`dc2core.geometry.scale_tilt_to_angle`), to the sweep's true angle off by a Gaussian error
    of ``error_std_deg`` (a stepper's dial, an orientation sensor: what it is off by over a sweep).
    A sweep whose estimate cannot be scaled (too little tilt; an angle its other rotations alone
    exceed) keeps its estimate, as the pipeline refuses it."""
    from .errors import GeometryError
    from .geometry import scale_tilt_to_angle, total_angle_deg

    rng = np.random.default_rng(seed)
    out = []
    for t, e, shape, sp in cases:
        t, e = np.asarray(t, float), np.asarray(e, float)
        angle = max(0.0, total_angle_deg(t) + float(rng.normal(0.0, error_std_deg)))
        try:
            e = scale_tilt_to_angle(e, angle)[0]
        except GeometryError:
            pass
        out.append((t, e, shape, sp))
    return out


def fit_known_angle_model(cases, error_std_deg: float, *, calibrated_on: str = "", seed: int = 0,
                          **kw) -> DriftModel:
    """:func:`fit_drift_model` on :func:`known_angle_cases`: the band of a sweep whose angle is given
    to within ``error_std_deg`` (its ``extra`` says so, and :func:`select_band` gives it only to such
    sweeps)."""
    m = fit_drift_model(known_angle_cases(cases, error_std_deg, seed=seed), calibrated_on=calibrated_on, **kw)
    return replace(m, extra={**m.extra, ANGLE_GIVEN: True, ANGLE_ERROR: float(error_std_deg)})


def load_drift_models(path) -> list[DriftModel]:
    """The bands of a band file: one drift model (``{"kind": "drift-model", ...}``), or several
    for different frame geometries (``{"kind": "drift-models", "bands": [...]}``, each band with
    its calibration sweeps' ``extra["pixel_spacing_mm_range"]``; :func:`select_band` picks one)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FileFormatError(f"cannot read a drift model: {e}", path=p) from e
    if isinstance(d, dict) and d.get("kind") == "drift-models":
        bands = d.get("bands")
        if not isinstance(bands, list) or not bands:
            raise FileFormatError("a drift-models file needs 'bands': a non-empty list of drift models", path=p)
        return [DriftModel.from_dict(b, path=p) for b in bands]
    return [DriftModel.from_dict(d, path=p)]


def save_drift_models(models, path) -> Path:
    """Write one band as a drift model, several as a drift-models file (atomically)."""
    from .estimators.base import save_json

    models = list(models)
    if not models:
        raise DC2Error("no drift model to save")
    if len(models) == 1:
        return models[0].save(path)
    return save_json({"kind": "drift-models", "bands": [m.to_dict() for m in models]}, path)


def _spacing_range(m: DriftModel):
    rng = (m.extra or {}).get("pixel_spacing_mm_range")
    return (float(rng[0]), float(rng[1])) if rng and len(rng) == 2 else None


def select_band(models, spacing=None, *, sweep_angle_given: bool = False) -> DriftModel | None:
    """The band for a sweep of pixel ``spacing`` (mm): the one whose calibration pixel-size range
    holds it, else the nearest (in log pixel size; its :meth:`DriftModel.geometry_warning` then
    says so). Without ``spacing``, or with one band, the first. Only bands of the sweep's kind are
    chosen: calibrated with its angle given (:func:`angle_given`) or not; None when the file holds
    none of that kind."""
    models = [m for m in models if angle_given(m) == bool(sweep_angle_given)]
    if not models:
        return None
    if spacing is None or len(models) == 1:
        return models[0]
    sp = float(np.exp(np.mean(np.log(np.ravel(spacing).astype(float)))))

    def distance(m):
        rng = _spacing_range(m)
        return math.inf if rng is None else abs(math.log(sp / min(max(sp, rng[0]), rng[1])))

    return min(models, key=distance)


def merge_bands(existing, new: DriftModel) -> list[DriftModel]:
    """``existing`` bands with ``new`` added: a band of the same kind (:func:`angle_given`) whose
    pixel-size range overlaps the new one's (or that has none) is replaced; the result is ordered
    by kind (the bands without a given angle first), then pixel size."""
    rng = _spacing_range(new)
    other = [m for m in existing if angle_given(m) != angle_given(new)]
    if rng is None:
        return sorted([*other, new], key=angle_given)
    kept = [m for m in existing if angle_given(m) == angle_given(new)
            and (r := _spacing_range(m)) is not None and (r[1] < rng[0] or r[0] > rng[1])]
    return sorted([*other, *kept, new], key=lambda m: (angle_given(m), (_spacing_range(m) or (0.0,))[0]))


def find_drift_model(estimator, estimate=None, spacing=None, *, sweep_angle_given: bool = False) -> DriftModel | None:
    """The drift model that goes with an estimator: embedded in a fitted JSON estimator
    (``uncertainty``), or beside its file as ``<stem>.uncertainty.json``; None if there is none.

    With ``estimate`` (its :class:`~dc2core.estimators.MotionEstimate` of a sweep): a blend that
    left all its members but one out of that sweep (``details["members"]``) made that member's
    estimate, so the band is that member's. With the sweep's pixel ``spacing``: of a file with
    bands for several frame geometries, the one for that pixel size (:func:`select_band`). With
    ``sweep_angle_given`` (the sweep's angle was given): a band calibrated so (:func:`angle_given`)
    where the file holds one for the sweep's pixel size, else the ordinary band (the caller says
    that it overstates)."""
    members = (getattr(estimate, "details", None) or {}).get("members") if estimate is not None else None
    if getattr(estimator, "kind", None) == "blend" and members and len(members) == len(estimator.members):
        used = [m for m, d in zip(estimator.members, members) if d.get("used")]
        if len(used) == 1 and len(used) < len(members):
            return find_drift_model(used[0].estimator, spacing=spacing, sweep_angle_given=sweep_angle_given)
    embedded = getattr(estimator, "uncertainty", None)  # optional in the estimator protocol
    if embedded is not None:
        return embedded
    path = (estimator.describe() or {}).get("path")
    if not path:
        return None
    p = Path(path)
    side = p.with_name(p.name.split(".")[0] + ".uncertainty.json")
    if not side.is_file():
        return None
    bands = load_drift_models(side)
    band = select_band(bands, spacing, sweep_angle_given=True) if sweep_angle_given else None
    if band is not None and (spacing is None or band.geometry_warning(spacing) is None):
        return band
    return select_band(bands, spacing)  # (a band for a given angle calibrated on other pixels is not used)
