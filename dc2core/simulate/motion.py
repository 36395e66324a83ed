"""Freehand base-to-apex transrectal sweeps: the probe's pose at every frame.

Model (world frame of :mod:`.phantom`): the probe tilts about a pivot (the anal
sphincter) ``pivot_mm`` behind its array centre, on the probe's own axis. A sweep is

- a tilt ``a(t)`` about the pivot's x axis from above the base to beyond the apex,
  driven by a speed that varies smoothly (+-40 %), with occasional short reversals;
- a push/pull ``y(t)`` along the probe axis and a lateral swing ``b(t)`` about the
  pivot's z axis, both slow drifts plus occasional sudden changes over 2-5 frames;
- a small roll about the probe axis and lateral slide;
- hand tremor on all six degrees of freedom (8-12 Hz at 20-30 frames/s, a few
  hundredths of a mm / degree).

``probe_to_world(t) = P Rz(b) Rx(a) Ry(roll) P^-1 T(slide, y, 0) T(0, -R, 0) Tremor``
with ``P`` the translation to the pivot. The inter-frame motions (image frame) that
result are a few tenths of a mm and of a degree per frame; the per-DOF statistics are
in docs/simulator.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import params_to_matrix


@dataclass(frozen=True)
class SweepPlan:
    """Drawn parameters of one sweep (recorded in the case's meta)."""

    pivot_mm: float
    tilt_start_deg: float
    tilt_end_deg: float
    frame_rate_hz: float
    n_reversals: int
    n_jerks: int
    push_mm: float
    tremor_mm: float
    tremor_deg: float

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _smooth_noise(rng: np.random.Generator, n: int, corr_frames: float) -> np.ndarray:
    """(n,) zero-mean, unit-std noise with a Gaussian correlation of ``corr_frames`` frames."""
    pad = int(4 * corr_frames) + 1
    w = rng.normal(0, 1, n + 2 * pad)
    k = np.exp(-0.5 * (np.arange(-pad, pad + 1) / max(corr_frames, 1e-3)) ** 2)
    out = np.convolve(w, k / np.sqrt(np.sum(k * k)), mode="same")[pad:pad + n]
    return out


def _steps(rng: np.random.Generator, n: int, count: int, size: float) -> np.ndarray:
    """Sum of ``count`` smoothed steps (sudden changes over 2-5 frames) of std ``size``."""
    out = np.zeros(n)
    t = np.arange(n)
    for _ in range(count):
        at, width = rng.uniform(0.1, 0.9) * n, rng.uniform(2.0, 5.0)
        with np.errstate(over="ignore"):  # far before the step exp overflows to inf: the step is exactly 0 there
            out += rng.normal(0, size) / (1 + np.exp(-(t - at) / (width / 4)))
    return out


def plan_sweep(rng: np.random.Generator, n_frames: int, *, center_y: float, half_length: float,
               probe_radius: float) -> SweepPlan:
    """Draw the parameters of a sweep across a gland ``half_length`` mm long (z) at depth ``center_y``.

    The pivot lies 25-70 mm behind the array centre; the tilt covers the gland (and up
    to 25 % more, or 10 % less) at 0.12-0.5 degrees per frame on average; a sweep too
    short for that at 0.5 degrees per frame covers the middle of the gland.
    """
    pivot = float(rng.uniform(25.0, 70.0))
    reach = gland_reach_deg(center_y, half_length, probe_radius, pivot)
    margin = rng.uniform(-0.1, 0.25)
    span = 2 * reach * (1 + margin)
    # the whole gland when that takes 0.12-0.5 degrees of tilt per frame; a short sweep at
    # 0.5 deg/frame covers its middle, a long one is slower (drawn +-20 %)
    per_frame = float(np.clip(span / max(n_frames - 1, 1) * rng.uniform(0.8, 1.2), 0.12, 0.5))
    span = min(span, per_frame * (n_frames - 1)) if n_frames > 1 else 0.0
    centre = rng.normal(0, 0.08) * reach
    return SweepPlan(
        pivot_mm=pivot, tilt_start_deg=centre + span / 2, tilt_end_deg=centre - span / 2,
        frame_rate_hz=float(rng.uniform(15, 30)), n_reversals=int(rng.poisson(0.8 * n_frames / 100)),
        n_jerks=int(rng.poisson(1.0 * n_frames / 100)), push_mm=float(rng.normal(-2.0, 2.5)),
        tremor_mm=float(rng.uniform(0.01, 0.05)), tremor_deg=float(rng.uniform(0.01, 0.06)),
    )


def sweep_poses(rng: np.random.Generator, plan: SweepPlan, n_frames: int, probe_radius: float) -> np.ndarray:
    """(T, 4, 4) ``probe_to_world`` (mm) of one sweep following ``plan``."""
    n = int(n_frames)
    # progress along the sweep: smooth speed, short reversals
    speed = 1.0 + 0.4 * _smooth_noise(rng, n, rng.uniform(6, 20)).clip(-2, 2)
    for _ in range(plan.n_reversals):
        at, length = int(rng.integers(0, max(n - 1, 1))), int(rng.integers(3, 9))
        speed[at:at + length] = -rng.uniform(0.3, 0.8)
    speed = np.maximum(speed, -1.0)
    prog = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    top = prog.max() - prog.min()
    prog = (prog - prog.min()) / top if top > 0 else np.zeros(n)
    if n > 1 and prog[-1] < prog[0]:
        prog = 1 - prog
    tilt = plan.tilt_start_deg + (plan.tilt_end_deg - plan.tilt_start_deg) * prog
    tilt += _steps(rng, n, plan.n_jerks, 1.0)
    swing = 1.5 * _smooth_noise(rng, n, rng.uniform(20, 60)) + _steps(rng, n, plan.n_jerks, 1.5)
    push = plan.push_mm * prog + 0.8 * _smooth_noise(rng, n, rng.uniform(15, 40))
    roll = 0.8 * _smooth_noise(rng, n, rng.uniform(20, 60))
    slide = 0.6 * _smooth_noise(rng, n, rng.uniform(20, 60))
    # tremor: 8-12 Hz at the frame rate, i.e. a correlation of a fraction of the period
    corr = max(plan.frame_rate_hz / rng.uniform(8, 12) / 4, 0.5)
    tremor = np.stack([plan.tremor_mm * _smooth_noise(rng, n, corr) for _ in range(3)]
                      + [plan.tremor_deg * _smooth_noise(rng, n, corr) for _ in range(3)], axis=1)
    pivot = np.eye(4)
    pivot[1, 3] = -probe_radius - plan.pivot_mm
    unpivot = np.linalg.inv(pivot)
    base = np.eye(4)
    base[1, 3] = -probe_radius
    out = np.empty((n, 4, 4))
    zeros = np.zeros(n)
    rot = params_to_matrix(np.stack([zeros, zeros, zeros, tilt, roll, swing], axis=1))
    # R = Rz(swing) Ry(roll) Rx(tilt) in the project's convention; the order differs from the
    # docstring's by second-order terms only (all angles small but the tilt)
    shift = params_to_matrix(np.stack([slide, push, zeros, zeros, zeros, zeros], axis=1))
    trem = params_to_matrix(tremor)
    for i in range(n):
        out[i] = pivot @ rot[i] @ unpivot @ shift[i] @ base @ trem[i]
    return out


def gland_reach_deg(center_y: float, half_length: float, probe_radius: float, pivot_mm: float, margin: float = 2.0) -> float:
    """Tilt (degrees) at which the plane leaves a gland ``half_length`` mm long (z) at depth ``center_y``."""
    return math.degrees(math.atan2(half_length + margin, center_y + probe_radius + pivot_mm))


# -- opt-in sweep kinds (probe families, cross-probe tests) ------------------------------------

#: Sweep kinds: "freehand" is the model above; "fan" rocks the probe about its own head (the
#: tilt axis a few mm behind the topmost imaged point), so the tilt about the lateral axis is
#: nearly the whole motion and the near field hardly moves out of plane.
MOTION_KINDS = ("freehand", "fan")


@dataclass(frozen=True)
class StyledSweepPlan(SweepPlan):
    """A :class:`SweepPlan` of an opt-in kind, with long reversals (the probe goes back over
    10-25 % of the sweep, then on)."""

    kind: str = "freehand"
    long_reversals: int = 0


def fan_pivot_range(probe_radius: float, half_angle_deg: float) -> tuple[float, float]:
    """(lo, hi) ``pivot_mm`` of a fan sweep: the axis 3-11 mm behind the fan's topmost point
    (``radius cos(half angle)`` from the apex), never more than 0.9 radius in front of the apex."""
    top = probe_radius * math.cos(math.radians(min(half_angle_deg, 90.0)))
    lo = max(3.0 - top, -0.9 * probe_radius)
    return lo, lo + 8.0


def plan_styled_sweep(rng: np.random.Generator, n_frames: int, *, kind: str, long_reversals: int, center_y: float,
                      half_length: float, probe_radius: float, half_angle_deg: float) -> StyledSweepPlan:
    """Draw a sweep of ``kind`` (see :data:`MOTION_KINDS`) with ``long_reversals`` long reversals."""
    if kind not in MOTION_KINDS:
        from ..errors import DC2Error

        raise DC2Error(f"unknown sweep kind {kind!r}; known: {', '.join(MOTION_KINDS)}")
    fan = kind == "fan"
    pivot = float(rng.uniform(*fan_pivot_range(probe_radius, half_angle_deg))) if fan else float(rng.uniform(25.0, 70.0))
    reach = gland_reach_deg(center_y, half_length, probe_radius, pivot)
    span = 2 * reach * (1 + rng.uniform(-0.1, 0.25))
    net = max(n_frames - 1, 1) * max(1.0 - 0.35 * long_reversals, 0.3)  # frames of net progress: a reversal goes back and on again
    if fan:  # the hand fans at its own pace (0.15-0.6 degrees per frame), across as much of the gland as that covers
        per_frame = float(rng.uniform(0.15, 0.6))
    else:
        per_frame = float(np.clip(span / max(net, 1) * rng.uniform(0.8, 1.2), 0.12, 0.5))
    span = min(span, per_frame * net) if n_frames > 1 else 0.0
    centre = rng.normal(0, 0.08) * reach
    rate = 0.5 if fan else 1.0
    return StyledSweepPlan(
        pivot_mm=pivot, tilt_start_deg=centre + span / 2, tilt_end_deg=centre - span / 2,
        frame_rate_hz=float(rng.uniform(15, 30)), n_reversals=int(rng.poisson(0.8 * rate * n_frames / 100)),
        n_jerks=int(rng.poisson(rate * n_frames / 100)), push_mm=float(rng.normal(0.0, 0.5) if fan else rng.normal(-2.0, 2.5)),
        tremor_mm=float(rng.uniform(0.01, 0.05)), tremor_deg=float(rng.uniform(0.01, 0.06)),
        kind=kind, long_reversals=int(long_reversals))


def styled_sweep_poses(rng: np.random.Generator, plan: StyledSweepPlan, n_frames: int, probe_radius: float) -> np.ndarray:
    """(T, 4, 4) ``probe_to_world`` of a :class:`StyledSweepPlan` (the composition of :func:`sweep_poses`)."""
    n = int(n_frames)
    fan = plan.kind == "fan"
    speed = 1.0 + 0.4 * _smooth_noise(rng, n, rng.uniform(6, 20)).clip(-2, 2)
    for _ in range(plan.n_reversals):
        at, length = int(rng.integers(0, max(n - 1, 1))), int(rng.integers(3, 9))
        speed[at:at + length] = -rng.uniform(0.3, 0.8)
    t, direction = np.arange(n), np.ones(n)
    for k in range(plan.long_reversals):  # spread over the sweep's middle; the hand slows, turns, speeds up
        length = max(int(rng.uniform(0.10, 0.25) * n), 2)
        centre = (k + 1) / (plan.long_reversals + 1) * n + rng.uniform(-0.1, 0.1) * n
        at = int(np.clip(centre - length / 2, 1, max(n - length - 1, 1)))
        turn = rng.uniform(1.5, 3.0)  # a turn takes about 4 x this many frames
        back = 0.5 * (np.tanh((t - at) / turn) - np.tanh((t - at - length) / turn))  # 0 -> 1 -> 0
        direction *= 1 - 2 * back
    speed = speed * direction
    speed = np.maximum(speed, -1.5)
    prog = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    top = prog.max() - prog.min()
    prog = (prog - prog.min()) / top if top > 0 else np.zeros(n)
    if n > 1 and prog[-1] < prog[0]:
        prog = 1 - prog
    tilt = plan.tilt_start_deg + (plan.tilt_end_deg - plan.tilt_start_deg) * prog
    tilt += _steps(rng, n, plan.n_jerks, 1.0)
    k = 0.4 if fan else 1.0  # a probe rocked on its head slides, swings and rolls less
    swing = k * (1.5 * _smooth_noise(rng, n, rng.uniform(20, 60)) + _steps(rng, n, plan.n_jerks, 1.5))
    push = plan.push_mm * prog + k * 0.8 * _smooth_noise(rng, n, rng.uniform(15, 40))
    roll = k * 0.8 * _smooth_noise(rng, n, rng.uniform(20, 60))
    slide = k * 0.6 * _smooth_noise(rng, n, rng.uniform(20, 60))
    corr = max(plan.frame_rate_hz / rng.uniform(8, 12) / 4, 0.5)
    tremor = np.stack([plan.tremor_mm * _smooth_noise(rng, n, corr) for _ in range(3)]
                      + [plan.tremor_deg * _smooth_noise(rng, n, corr) for _ in range(3)], axis=1)
    pivot = np.eye(4)
    pivot[1, 3] = -probe_radius - plan.pivot_mm
    unpivot = np.linalg.inv(pivot)
    base = np.eye(4)
    base[1, 3] = -probe_radius
    zeros = np.zeros(n)
    rot = params_to_matrix(np.stack([zeros, zeros, zeros, tilt, roll, swing], axis=1))
    shift = params_to_matrix(np.stack([slide, push, zeros, zeros, zeros, zeros], axis=1))
    trem = params_to_matrix(tremor)
    return np.stack([pivot @ rot[i] @ unpivot @ shift[i] @ base @ trem[i] for i in range(n)])
