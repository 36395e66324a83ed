"""A motion estimator whose in-plane motion comes from image registration (``kind = "registered"``).

In-plane motion (tx, ty, az) is directly observable: the speckle and the anatomy move within
the plane, and rigid registration of adjacent frames on the imaging field recovers it with
r = 0.98-1.00 on every probe family of the simulator, calibrated or not
(:mod:`dc2core.estimators.registration`). A motion network that sees the fan at 64 x 64 (about
1 mm per pixel, coarser than the speckle) gets r of about 0.05 there. Out-of-plane motion
(tz, ax, ay) is not observable that way: it comes from the *base* estimator (by default the
bundled DC2-Net), which learned it from the anatomy and what is left of the speckle.

:class:`RegisteredEstimator` runs both, the registration on a second thread beside the base
(the registration's OpenCV calls release the GIL), and keeps the base's tz, ax, ay with the
registration's tx, ty, az. Mixing the two halves of the Euler parameters is the small-motion
composition of the two estimates (inter-frame rotations are fractions of a degree).

Saved as ``{"kind": "registered", "base": "NET.safetensors" | "EST.json", "registration":
{...}}``; a relative ``base`` is relative to the JSON file's folder. The bundled default
(``dc2core/weights/dc2net_small_registered.json``) is the bundled DC2-Net with registration
in-plane.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DC2Error
from .base import MotionEstimate, motion_estimate, save_json
from .registration import RegistrationConfig, register_sweep, registration_warnings, sweep_field

__all__ = ["RegisteredEstimator", "INPLANE"]

#: The columns of the (T-1, 6) motion that registration replaces: tx, ty, az.
INPLANE = [0, 1, 5]

#: RMS error of the registration's tx, ty (mm) and az (deg) on a 320-pixel working grid, as the
#: default runs it (docs/results.md, "Cross-probe", the registration study's 320-pixel row):
#: the in-plane std the estimate reports.
INPLANE_STD = (0.010, 0.024, 0.014)


@dataclass
class RegisteredEstimator:
    """``base``'s out-of-plane motion with in-plane motion by registration (module docstring).

    Attributes:
        base: any estimator of the protocol (a :class:`LearnedEstimator` by default).
        registration: the registration's settings.
        path: the JSON file it was loaded from (None when built in code).
        base_source: ``base`` as the JSON gave it (for :meth:`to_dict`).
    """

    base: object
    registration: RegistrationConfig = RegistrationConfig()
    path: str | None = None
    base_source: str | None = None
    uncertainty: object = field(default=None, repr=False)
    kind = "registered"

    def fit(self, train_sweeps) -> "RegisteredEstimator":
        raise DC2Error("a registered estimator is not fitted: fit or calibrate its base, then wrap it")

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        sweep.require_frames(2, why="motion estimation")
        with ThreadPoolExecutor(max_workers=1) as pool:  # (the pipeline's sweeps carry their field, found once)
            reg_job = pool.submit(register_sweep, sweep.frames, sweep.spacing, sweep_field(sweep), self.registration)
            est = self.base.predict(sweep, progress=progress)
            try:
                reg = reg_job.result()
            except DC2Error as e:  # e.g. a field too small to register: the base's own in-plane motion
                return est._replace(warnings=tuple(est.warnings) + (
                    f"registration: not used ({e}); the in-plane motion is the base estimator's",),
                    details={**dict(est.details or {}), "inplane": "base"})
        params = np.array(est.params, dtype=np.float64)
        params[:, INPLANE] = reg["params"]
        std = None if est.std is None else np.array(est.std, dtype=np.float64)
        if std is not None:
            std[:, INPLANE] = INPLANE_STD
        warnings = list(est.warnings) + registration_warnings(reg["failed"], len(params))
        details = {**dict(est.details or {}), "inplane": "registration", "gaps_not_converged": reg["failed"]}
        return motion_estimate(params, std=std, warnings=warnings, details=details)

    def describe(self) -> dict:
        base = self.base.describe()
        return {"kind": self.kind, "inplane": "registration", "out_of_plane": base.get("kind"), "path": self.path,
                "bundled": bool(base.get("bundled")), "base": base, "registration": self.registration.to_dict()}

    def to_dict(self) -> dict:
        if self.base_source is None:
            path = (self.base.describe() or {}).get("path")
            if not path:
                raise DC2Error("cannot save a registered estimator whose base has no file")
            self.base_source = str(path)
        return {"kind": self.kind, "base": self.base_source, "registration": self.registration.to_dict()}

    @classmethod
    def from_dict(cls, d: dict, *, folder=None, device="cpu", stride: int = 1, batch_size: int = 16) -> "RegisteredEstimator":
        from . import load_estimator

        src = d.get("base")
        if not isinstance(src, str) or not src:
            raise DC2Error("a registered estimator needs 'base': the path of its network (.safetensors) or "
                           "estimator (.json)")
        p = Path(src)
        if not p.is_absolute() and folder is not None:
            p = Path(folder) / p
        if p.suffix.lower() == ".json" and p.is_file():
            import json

            if (json.loads(p.read_text()) or {}).get("kind") == cls.kind:
                raise DC2Error(f"a registered estimator's base cannot itself be registered ({p})")
        base = load_estimator(p, device=device, stride=stride, batch_size=batch_size)
        return cls(base=base, registration=RegistrationConfig.from_dict(d.get("registration")), base_source=src)

    def save(self, path):
        return save_json(self.to_dict(), path)
