"""The motion-estimator protocol: a sweep in, one inter-frame motion per gap out.

Convention (fixed for every estimator, see docs/conventions.md): gap ``i`` of a sweep of ``T``
frames is the motion ``inv(F_i) @ F_(i+1)`` of frame ``i+1`` expressed in frame ``i``'s image
frame, as six parameters (tx, ty, tz) mm and (ax, ay, az) degrees
(:func:`dc2core.geometry.params_to_matrix`). An estimator never sees the sweep's tracking:
callers pass ``sweep.with_(poses=None)``, and estimators must not read ``sweep.poses``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from ..errors import DC2Error


class MotionEstimate(NamedTuple):
    """What :meth:`MotionEstimator.predict` returns.

    Attributes:
        params: (T-1, 6) inter-frame motion ``inv(F_i) @ F_(i+1)``, mm and degrees.
        motions: (T-1, 4, 4) the same as rigid matrices.
        std: (T-1, 6) per-gap standard deviation of ``params`` (mm, deg) where the method
            has one, else None.
        warnings: how the input differs from what the estimator was made for (empty if it does not).
        details: method-specific extras (window starts, gaps without information, ...).
    """

    params: np.ndarray
    motions: np.ndarray
    std: np.ndarray | None = None
    warnings: tuple[str, ...] = ()
    details: dict[str, Any] = {}


def motion_estimate(params, *, std=None, warnings=(), details=None, n_gaps: int | None = None) -> MotionEstimate:
    """Build a checked :class:`MotionEstimate` from (T-1, 6) parameters [mm, deg]."""
    from ..geometry import params_to_matrix

    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 6 or (n_gaps is not None and p.shape[0] != n_gaps):
        want = f"({n_gaps}, 6)" if n_gaps is not None else "(T-1, 6)"
        raise DC2Error(f"an estimator must return motion of shape {want}, got {p.shape}")
    if not np.isfinite(p).all():
        raise DC2Error("an estimator returned NaN or infinite motion")
    s = None if std is None else np.asarray(std, dtype=np.float64)
    if s is not None and s.shape != p.shape:
        raise DC2Error(f"motion std must have the motion's shape {p.shape}, got {s.shape}")
    return MotionEstimate(params=p, motions=params_to_matrix(p), std=s, warnings=tuple(warnings),
                          details=dict(details or {}))


@runtime_checkable
class MotionEstimator(Protocol):
    """Anything that estimates a sweep's inter-frame motion from its images.

    Attributes:
        kind: the registry name of the method ("learned", "linear", "decorrelation", ...).

    Optionally ``uncertainty``: a :class:`dc2core.uncertainty.DriftModel` calibrated for it (a
    fitted JSON estimator carries it under "uncertainty"; a network's sits beside its file as
    ``<stem>.uncertainty.json``).
    """

    kind: str

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        """Motion of every gap of ``sweep`` (T >= 2 frames; the tracking is not used)."""

    def describe(self) -> dict:
        """JSON-serialisable description for reports (method, file, what it was made from)."""


def frames_needed(estimator) -> int:
    """The fewest frames ``estimator.predict`` takes: 2, or a network's window N (of a wrapper's
    ``base``, or of a blend's members that may not be left out), so that a caller can check its
    sweeps before any of them is estimated."""
    members = getattr(estimator, "members", None)
    if members is not None:
        return max([2] + [frames_needed(m.estimator) for m in members if not m.optional])
    base = getattr(estimator, "base", None)
    if base is not None:
        return max(2, frames_needed(base))
    n = getattr(estimator, "n_frames", 2)
    return max(2, int(n)) if isinstance(n, (int, np.integer)) else 2


def save_json(obj: dict, path) -> Path:
    """Write ``obj`` as JSON atomically (temporary file, then rename)."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)
    return path
