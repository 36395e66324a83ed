"""The causal trajectory of ``dc2 live``: one pose per frame as it arrives, O(1) per frame
(see :mod:`dc2core.live` for the conventions and the stream around it)."""
from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .errors import DC2Error, SweepError

__all__ = ["CausalTracker", "CausalTiltScale", "CausalReadings"]


class CausalTracker:
    """Frame-by-frame causal poses ``F_t`` (image frame t -> image frame 0), O(1) per frame.

    Args:
        estimator: from :func:`dc2core.estimators.load_estimator`. A :class:`LearnedEstimator`
            runs its network on the last N frames (preprocessed once each); a
            :class:`RegisteredEstimator` of a network (the default) does the same and takes each
            gap's in-plane motion from registering the new frame to the previous one
            (:class:`~dc2core.estimators.registration.FrameRegistration`, each frame's pyramid
            built once); a blend (:class:`~dc2core.estimators.BlendEstimator`) runs its first
            required member that way (its other members read the whole sequence: the speckle-net's
            turn test looks at frames on both sides of a turn); any other estimator is asked for
            the motion of the last 2 frames.

    Attributes:
        window: frames each estimate sees (N, or 2).
        inplane: "registration" or "network" (where the in-plane motion of a network's gaps comes
            from; "network" also when the field was too small to register).
        first_estimate: index of the first frame whose pose came from an estimate (None: none yet).
        gaps_without_estimate: gaps given the identity because no estimate was possible.
    """

    def __init__(self, estimator):
        from .estimators import BlendEstimator, LearnedEstimator, RegisteredEstimator

        if isinstance(estimator, BlendEstimator):
            estimator = estimator.primary
        self.estimator = estimator
        net = estimator.base if isinstance(estimator, RegisteredEstimator) else estimator
        self.model = net.model if isinstance(net, LearnedEstimator) else None
        self.registration = estimator.registration if self.model is not None and net is not estimator else None
        self.inplane = "registration" if self.registration is not None else "network"
        self.reg = None  # FrameRegistration, from the first full window on
        self._pool = ThreadPoolExecutor(max_workers=1) if self.registration is not None else None
        self.window = self.model.n_frames if self.model is not None else 2
        self.frames: deque = deque(maxlen=self.window)
        self.pre: deque = deque(maxlen=self.window)
        self.geom = None
        self.field = None  # (H, W) bool imaging field (--plus-settings), else detected
        self.pose = np.eye(4)
        self.count = 0
        self.first_estimate = None
        self.gaps_without_estimate = 0
        if self.model is not None:  # pay the imports and the slow first forward pass before the stream
            import cv2  # noqa: F401 - used by apply_preprocess
            import scipy.ndimage  # noqa: F401 - used by fit_preprocess

            s = self.model.size
            self.model.predict(np.zeros((1, 1, self.window, s, s), np.float32))

    def add(self, frames, spacing) -> list[np.ndarray]:
        """Take the next frames (in order; several when they queued up); return their ``F_t`` (4, 4).

        A network estimates the windows of all of them in one forward pass (cheaper per window
        than one pass each, so a backlog drains faster than it built up).
        """
        from .estimators.registered import INPLANE
        from .geometry import orthonormalize, params_to_matrix

        steps = [self._step(f, spacing) for f in frames]  # per frame: None, a motion, or (window, power, task)
        windows = [st[0] for st in steps if isinstance(st, tuple)]
        if windows:
            tasks = [st[2] for st in steps if isinstance(st, tuple)]
            job = self._pool.submit(self._registrations, tasks, spacing) if self.registration is not None else None
            params = iter(self.model.predict(np.stack(windows)[:, None]))  # the registration runs beside it
            inplane = iter(job.result() if job is not None else [None] * len(tasks))
        out = []
        for st in steps:
            t = self.count - len(steps) + len(out)
            if isinstance(st, tuple):
                p = np.array(next(params), dtype=np.float64)
                ip = next(inplane)
                if ip is not None:
                    p[INPLANE] = ip
                st = np.linalg.matrix_power(params_to_matrix(p), st[1])
            if st is None:
                self.gaps_without_estimate += t > 0
            else:
                self.first_estimate = t if self.first_estimate is None else self.first_estimate
                self.pose = self.pose @ st
                self.pose[:3, :3] = orthonormalize(self.pose[:3, :3])
            out.append(self.pose.copy())
        return out

    def _step(self, frame, spacing):
        """Frame t's gap t-1: None (no estimate), a (4, 4) motion, or (window (N, S, S), power,
        registration task: the warm-up window (N, H, W) or this frame (H, W))."""
        from .sweep import Sweep

        t = self.count
        self.count += 1
        self.frames.append(frame)
        if t == 0:
            return None
        if self.model is None:
            try:
                return self.estimator.predict(Sweep(np.stack(self.frames), spacing, field=self.field)).motions[-1]
            except DC2Error:
                return None
        from .preprocess import apply_preprocess, fit_preprocess

        cfg = self.model.config.preprocess
        if self.geom is None:
            if len(self.frames) < self.window:
                return None
            try:
                self.geom = fit_preprocess(Sweep(np.stack(self.frames), spacing, field=self.field), cfg)
            except SweepError:  # no fan yet (blank frames): try again with the next window
                return None
            self.pre.extend(apply_preprocess(np.stack(self.frames), self.geom, cfg))
            # the warm-up frames were sent at the last pose: their gaps take the window's motion
            return np.stack(self.pre), self.window - 1, np.stack(self.frames)
        self.pre.append(apply_preprocess(frame[None], self.geom, cfg)[0])
        return np.stack(self.pre), 1, frame

    def _registrations(self, tasks, spacing) -> list:
        """The registered in-plane motion (3,) of each task's gap, in order (None: not registered).
        A (N, H, W) task is the warm-up window: the mean of its N-1 gaps."""
        from .estimators.registration import FrameRegistration, sweep_field
        from .sweep import Sweep

        out = []
        for task in tasks:
            if task.ndim == 3 and self.registration is not None:
                try:
                    self.reg = FrameRegistration(task.shape[1:], spacing,
                                                 sweep_field(Sweep(task, spacing, field=self.field)), self.registration)
                except (DC2Error, SweepError):  # a field too small to register: the network's in-plane motion
                    self.registration, self.inplane, self.reg = None, "network", None
            if self.reg is None:
                out.append(None)
            elif task.ndim == 3:
                gaps = [self.reg.add(f) for f in task]
                out.append(np.mean([g[0] for g in gaps[1:]], axis=0))
            else:
                out.append(self.reg.add(task)[0])
        return out


class CausalTiltScale:
    """The causal trajectory's tilt scaled, frame by frame, to the angle an orientation sensor on the
    probe has turned so far (``dc2 live --orientation-sensor``), as the offline pass scales the whole
    sweep's (:func:`dc2core.pipeline.with_sweep_angle`).

    At frame t the sensor has turned by ``angle(S_a^T S_t)`` since the first frame ``a`` with a
    reading; that angle does not depend on the sensor's mount. Every gap's tilt (``ax``) so far is
    scaled by one factor ``k`` that makes the estimate turn as far from frame ``a`` to ``t``; the pose
    sent for frame t is the scaled gaps chained from frame 0. ``k`` is refined once per frame from
    the last frame's (``k * sensor / estimate``), which converges within a few frames because it
    moves slowly. Below ``MIN_DEG`` of turn (sensor or estimate) the ratio is noise, so ``k`` stays
    where it is (1 at the start), and it is phased in up to ``FULL_DEG``; it moves by at most
    ``MAX_STEP`` a frame, is held within ``K_RANGE``, and is held where less than ``MIN_TILT_SHARE``
    of the estimated turn is tilt. Each frame costs two chains of its gaps (0.8 ms a frame on average over 2000 frames here:
    ``python -m benchmarks.surface_mesh``)."""

    MIN_DEG = 2.0
    FULL_DEG = 5.0
    K_RANGE = (1.0 / 3.0, 3.0)
    #: The factor moves by at most this much a frame: a single glitched reading (a sensor's jump)
    #: turns one sent pose by a fraction of a degree, not by tens.
    MAX_STEP = 0.15
    #: A reading that turned more than this from the last one used (degrees, one frame: 300 deg/s at
    #: 30 frames/s, beyond a hand's sweep) is a glitch, not a reading: left out.
    MAX_READING_STEP_DEG = 10.0
    #: Below this share of the estimated turn coming from the tilt, the turn is not a tilt (a roll,
    #: a rocking sweep): scaling the tilt would not make it right, so the factor is held.
    MIN_TILT_SHARE = 0.5

    def __init__(self):
        self.gaps: list[np.ndarray] = []  # (6,) per gap, from the causal poses
        self.prev = None
        self.ref = None  # (frame index a, its sensor rotation)
        self.k = 1.0
        self.frames_scaled = 0
        self.frames_without_reading = 0
        self.readings_left_out = 0  # glitches (MAX_READING_STEP_DEG)
        self._last_rotation = None

    def add(self, pose: np.ndarray, rotation: np.ndarray | None) -> np.ndarray:
        """Frame t's causal pose ``F_t`` (the tracker's) and its sensor rotation (None: no reading
        yet) -> the pose to send."""
        from .geometry import invert_rigid, matrix_to_params, rotation_angle_deg

        if self.prev is not None:
            self.gaps.append(matrix_to_params(invert_rigid(self.prev) @ pose))
        self.prev = np.array(pose, dtype=np.float64)
        t = len(self.gaps)
        if rotation is not None and self._last_rotation is not None and \
                rotation_angle_deg(self._last_rotation.T @ rotation) > self.MAX_READING_STEP_DEG:
            rotation, self.readings_left_out = None, self.readings_left_out + 1
        if rotation is not None:
            self._last_rotation = np.asarray(rotation, dtype=np.float64)
        if rotation is None:
            self.frames_without_reading += 1
        elif self.ref is None:
            self.ref = (t, np.asarray(rotation, dtype=np.float64))
        if t == 0:
            return self.prev.copy()
        if self.ref is None or rotation is None or self.ref[0] >= t:
            return self._chain(self.k)
        a, s_a = self.ref
        sensor = rotation_angle_deg(s_a.T @ rotation)
        head, rel = self._products(self.k, a)
        est = rotation_angle_deg(rel[:3, :3])
        tilt = abs(self.k * float(np.sum(np.asarray(self.gaps[a:])[:, 3])))  # the scaled tilt's share of the turn
        if min(sensor, est) < self.MIN_DEG or tilt < self.MIN_TILT_SHARE * est:
            return self._pose(head, rel)  # too little turn to read a ratio, or a turn that is not a tilt
        w = min(1.0, (min(sensor, est) - self.MIN_DEG) / (self.FULL_DEG - self.MIN_DEG))
        target = self.k * sensor / est  # the factor that would make the chain turn as the sensor did
        step = float(np.clip(w * (target - self.k), -self.MAX_STEP, self.MAX_STEP))  # one glitched reading moves it little
        self.k = float(np.clip(self.k + step, *self.K_RANGE))
        self.frames_scaled += 1
        return self._pose(*self._products(self.k, a))

    def _chain(self, k: float) -> np.ndarray:
        """The pose of the last frame with every gap's tilt scaled by ``k``."""
        return self._pose(*self._products(k, len(self.gaps)))

    def _products(self, k: float, a: int) -> tuple[np.ndarray, np.ndarray]:
        """(the chain of gaps 0..a-1, the chain of gaps a..t-1), tilts scaled by ``k``."""
        from .geometry import params_to_matrix

        p = np.asarray(self.gaps, dtype=np.float64).reshape(-1, 6)
        if k != 1.0:
            p = p.copy()
            p[:, 3] *= k
        m = params_to_matrix(p) if len(p) else np.zeros((0, 4, 4))
        return _product(m[:a]), _product(m[a:])

    @staticmethod
    def _pose(head: np.ndarray, rel: np.ndarray) -> np.ndarray:
        from .geometry import orthonormalize

        out = head @ rel
        out[:3, :3] = orthonormalize(out[:3, :3])
        return out


def _product(m: np.ndarray) -> np.ndarray:
    """``m[0] @ m[1] @ ... @ m[-1]`` of (n, 4, 4) matrices (the identity for none), by pairwise
    halving: log2(n) batched products instead of n Python-level ones."""
    m = np.asarray(m, dtype=np.float64)
    if len(m) == 0:
        return np.eye(4)
    while len(m) > 1:
        if len(m) % 2:
            m = np.concatenate([m, np.eye(4)[None]])
        m = np.matmul(m[0::2], m[1::2])
    return m[0].copy()


class CausalReadings:
    """An orientation sensor's valid readings as they arrive, and the one for each frame."""

    #: A reading older than this (s) before its frame is no reading of that frame: a sensor that
    #: stopped would otherwise hold the sweep's angle while the images go on turning.
    STALE_S = 0.25

    def __init__(self):
        self.readings: list[tuple[float, float, np.ndarray]] = []  # (header timestamp, arrival, rotation)

    def add(self, timestamp: float, arrival: float, rotation: np.ndarray) -> None:
        self.readings.append((float(timestamp), float(arrival), np.asarray(rotation, dtype=np.float64)))

    def for_frame(self, timestamp: float, arrival: float) -> np.ndarray | None:
        """The rotation for a frame stamped ``timestamp`` (arrived at ``arrival``), from the readings
        arrived so far: the latest stamped at or before it (PLUS Server stamps a frame's IMAGE and
        TRANSFORMs alike), or, for a stream whose stamps are unusable (0, or more than a second from
        the frame's: another clock), the latest to arrive. None: no reading yet, or only one older
        than :data:`STALE_S`."""
        from .io.timing import TOLERANCE_S

        if not self.readings:
            return None
        last_ts, last_arrival, last = self.readings[-1]
        if timestamp <= 0 or last_ts <= 0 or abs(last_ts - timestamp) > 1.0:
            return last if arrival - last_arrival <= self.STALE_S else None
        for ts, _, rot in reversed(self.readings):
            if ts <= timestamp + TOLERANCE_S:
                return rot if timestamp - ts <= self.STALE_S else None
        return None
