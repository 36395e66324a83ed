"""A weighted average of motion estimators that read different cues (``kind = "blend"``).

On a probe nobody has calibrated, every estimator's out-of-plane motion is off by a factor that
depends on the probe, and estimators that read different cues are off in different ways. The
bundled DC2-Net reads a 64 x 64 view of the whole fan (anatomy, and what is left of the speckle);
the speckle-net reads native-resolution speckle patches at known depths, whose decorrelation
follows the elevational beam of the probes it was trained on. On the simulator's two probe
families that neither saw, DC2-Net under-read the abdominal probe's elevational motion by about
half while the speckle-net over-read the endocavity probe's deep rows by 13-24 %, so each one is
the better of the two on one family and the worse on the other; their mean was never the worst
of the three and was the best on sweeps of unseen seeds (docs/results.md, "Uncalibrated: a blend
of two cues"). A blend is for a probe you cannot calibrate; with tracked sweeps of your probe,
``dc2 calibrate`` does better.

Each gap's motion is the weighted mean of the members' (T-1, 6) parameters (inter-frame motions
are small, so the mean of the Euler parameters is the mean motion to first order). A member
marked ``optional`` is left out of a sweep when its own input check says the sweep lies outside
its training ranges (its warning "... outside the training range ..."), as long as a member is
left (and so is an optional member that cannot estimate the sweep at all, a
:class:`~dc2core.errors.DC2Error`): the speckle-net reads native pixels and does not resolve the speckle of frames whose pixels
are much coarser than its training sweeps' (a 59 % drift rate on 0.33-0.51 mm pixels, against 14 %
for DC2-Net). The estimate says which members were used (``details["members"]``).

The per-gap std, where every member used has one, is the weighted sum of the members' stds: the
members' errors are not independent (they see the same frames), and the sum is the bound that
assumes nothing about how they correlate.

Saved as ``{"kind": "blend", "members": [{"path": "A.json", "weight": 0.5}, {"path": "B.json",
"weight": 0.5, "optional": true}]}``; relative paths are relative to the JSON file's folder.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DC2Error
from .base import MotionEstimate, motion_estimate, save_json

__all__ = ["BlendEstimator", "BlendMember", "OUT_OF_RANGE"]

#: The phrase of an estimator's input warning that leaves an optional member out
#: (:func:`dc2core.estimators.learned.input_warnings`, the speckle-net's spacing check).
OUT_OF_RANGE = "outside the training range"


@dataclass
class BlendMember:
    """One estimator of a blend, its weight, and whether it may be left out (module docstring)."""

    estimator: object
    weight: float
    optional: bool = False
    source: str | None = None  # the path as the JSON gave it (for :meth:`BlendEstimator.to_dict`)


@dataclass
class BlendEstimator:
    """The weighted mean of its members' motion (module docstring).

    Attributes:
        members: at least two :class:`BlendMember`, at least one of them not optional.
        path: the JSON file it was loaded from (None when built in code).
    """

    members: list
    path: str | None = None
    uncertainty: object = field(default=None, repr=False)
    kind = "blend"

    def __post_init__(self) -> None:
        if len(self.members) < 2:
            raise DC2Error(f"a blend needs at least two members, got {len(self.members)}")
        for m in self.members:
            if not (np.isfinite(m.weight) and m.weight > 0):
                raise DC2Error(f"a blend member's weight must be a positive number, got {m.weight!r}")
            if isinstance(m.estimator, BlendEstimator):
                raise DC2Error("a blend's member cannot itself be a blend")
        if all(m.optional for m in self.members):
            raise DC2Error("a blend needs a member that is not optional")

    def fit(self, train_sweeps) -> "BlendEstimator":
        raise DC2Error("a blend is not fitted: fit or calibrate its members, then blend them")

    @property
    def primary(self):
        """The first member that is not optional (what ``dc2 live`` runs, frame by frame)."""
        return next(m.estimator for m in self.members if not m.optional)

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        from .registration import shared_registrations

        sweep.require_frames(2, why="motion estimation")
        estimates, why_out = [], {}  # why_out: member index -> why it was left out
        with shared_registrations():  # the members' in-plane registrations, done once
            for i, m in enumerate(self.members):
                check = getattr(m.estimator, "input_warnings", None) if m.optional else None
                est, why = None, _out_of_range(check(sweep)) if check is not None else None
                if why is None:  # not left out by its input check alone: run it
                    try:
                        est = m.estimator.predict(sweep, progress=progress)
                    except DC2Error as e:
                        if not m.optional:
                            raise
                        why = f"it could not estimate this sweep: {e}"
                    else:
                        why = _out_of_range(est.warnings) if m.optional else None
                estimates.append(est)
                if why is not None:
                    why_out[i] = why
        used = [i not in why_out for i in range(len(self.members))]
        weights = np.array([m.weight if u else 0.0 for m, u in zip(self.members, used)])
        weights /= weights.sum()
        kept = [(w, e) for w, e in zip(weights, estimates) if w > 0]
        params = sum(w * np.asarray(e.params, dtype=np.float64) for w, e in kept)
        std = None
        if all(e.std is not None for _, e in kept):
            std = sum(w * np.asarray(e.std, dtype=np.float64) for w, e in kept)
        warnings, members = [], []
        for i, (m, e, u, w) in enumerate(zip(self.members, estimates, used, weights)):
            name = _member_name(m)
            if u:
                warnings += list(e.warnings)
            else:
                warnings.append(f"blend: {name} left out of this sweep ({why_out[i]})")
            members.append({"estimator": name, "weight": float(w), "used": bool(u)})
        return motion_estimate(params, std=std, warnings=warnings,
                               details={"members": members,
                                        "member_details": [dict(e.details or {}) if e is not None else None
                                                           for e in estimates]})

    def describe(self) -> dict:
        descs = [m.estimator.describe() for m in self.members]
        weights = Path(__file__).resolve().parent.parent / "weights"  # the blend shipped there is bundled
        bundled = self.path is not None and Path(self.path).resolve().parent == weights
        return {"kind": self.kind, "path": self.path, "bundled": bundled,
                "members": [{"weight": m.weight, "optional": m.optional, **d} for m, d in zip(self.members, descs)]}

    def to_dict(self) -> dict:
        out = []
        for m in self.members:
            src = m.source or (m.estimator.describe() or {}).get("path")
            if not src:
                raise DC2Error("cannot save a blend whose member has no file")
            out.append({"path": str(src), "weight": float(m.weight), **({"optional": True} if m.optional else {})})
        return {"kind": self.kind, "members": out}

    @classmethod
    def from_dict(cls, d: dict, *, folder=None, device="cpu", stride: int = 1, batch_size: int = 16) -> "BlendEstimator":
        from . import load_estimator

        rows = d.get("members")
        if not isinstance(rows, list) or len(rows) < 2:
            raise DC2Error("a blend needs 'members': a list of at least two {\"path\": ..., \"weight\": ...}")
        members = []
        for i, r in enumerate(rows):
            if not isinstance(r, dict) or not isinstance(r.get("path"), str) or not r["path"]:
                raise DC2Error(f"blend member {i} needs a 'path' (an estimator file)")
            try:
                weight = float(r.get("weight", 1.0))
            except (TypeError, ValueError) as e:
                raise DC2Error(f"blend member {i}: 'weight' must be a number, got {r.get('weight')!r}") from e
            p = Path(r["path"])
            if not p.is_absolute() and folder is not None:
                p = Path(folder) / p
            if p.suffix.lower() == ".json" and p.is_file():
                try:
                    inner = json.loads(p.read_text())
                except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                    inner = None  # load_estimator names the file and what is wrong with it
                if isinstance(inner, dict) and inner.get("kind") == cls.kind:
                    raise DC2Error(f"a blend's member cannot itself be a blend ({p})")
            est = load_estimator(p, device=device, stride=stride, batch_size=batch_size)
            members.append(BlendMember(est, weight, bool(r.get("optional", False)), source=r["path"]))
        return cls(members=members)

    def save(self, path):
        return save_json(self.to_dict(), path)


def _out_of_range(warnings) -> str | None:
    """The first warning saying the input is outside the training range, reworded so that the
    trust verdict does not count it for a member the blend left out; None when there is none."""
    w = next((w for w in warnings if OUT_OF_RANGE in w), None)
    return None if w is None else w.replace(OUT_OF_RANGE, "beyond the range it was trained on")


def _member_name(m: BlendMember) -> str:
    d = m.estimator.describe() or {}
    path = d.get("path") or m.source
    return f"{d.get('kind', type(m.estimator).__name__)} ({Path(path).name})" if path else str(d.get("kind"))
