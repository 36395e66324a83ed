"""Learned motion estimation: a motion network (DC2-Net, its ablations, the learned baselines)
run over a whole sweep in sliding windows.

For a sweep of T frames and a model taking N frames, windows start at 0, stride, 2 stride, ...
and always at T - N, so every gap is covered. Window k (frames k .. k+N-1) predicts the mean
motion of its N-1 gaps (paper eq. 1); that estimate is assigned to each of those gaps, and the
several estimates of one gap are averaged on SE(3) (:func:`dc2core.geometry.average_rigid`:
quaternion mean + mean translation). Frames are preprocessed and fed in chunks, so memory is
bounded whatever T.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DC2Error, SweepError
from ..geometry import average_rigid, matrix_to_params, params_to_matrix
from ..preprocess import apply_preprocess, fit_preprocess
from ..trust import outside_range
from .base import MotionEstimate

__all__ = ["LearnedEstimator", "estimate_motion", "estimate_from_preprocessed", "window_starts", "gap_motions",
           "input_warnings"]


#: Windows past which a sweep runs faster through torch than ONNX Runtime, import included
#: (about 1.0 s of import and load over about 3.5 ms a window, measured on the project's 2-vCPU
#: machine: docs/benchmarks.md). Shorter sweeps and `dc2 live` (one window at a time) stay on
#: ONNX Runtime.
TORCH_PAYS_WINDOWS = 300


def window_starts(n_frames_total: int, n: int, stride: int) -> np.ndarray:
    """Start frames of the windows: 0, stride, ... and T - N (sorted, unique).

    A window of N frames covers N - 1 gaps, so a stride above N - 1 would leave gaps that
    no window sees: refused.
    """
    if not 1 <= stride <= max(1, n - 1):
        raise DC2Error(f"window stride must be between 1 and N - 1 = {max(1, n - 1)} (a larger stride leaves "
                       f"frame gaps that no window of {n} frames covers), got {stride}")
    last = n_frames_total - n
    s = np.arange(0, last + 1, stride)
    if s[-1] != last:
        s = np.append(s, last)
    return s


def gap_motions(starts: np.ndarray, window_params: np.ndarray, n_gaps: int, n: int) -> np.ndarray:
    """Per-window mean motions -> (n_gaps, 4, 4) per-gap motions, averaged on SE(3).

    Gap g is covered by windows with ``start <= g <= start + N - 2``. Gaps are grouped by how
    many windows cover them, and each group is averaged in one vectorised call.
    """
    mats = params_to_matrix(window_params)  # (K, 4, 4)
    starts = np.asarray(starts)
    g = np.arange(n_gaps)
    cover = (starts[None, :] <= g[:, None]) & (g[:, None] <= starts[None, :] + n - 2)  # (G, K)
    counts = cover.sum(1)
    if (counts == 0).any():
        raise ValueError(f"gap {int(np.argmin(counts))} is covered by no window")
    out = np.empty((n_gaps, 4, 4))
    order = np.argsort(~cover, axis=1, kind="stable")  # covering windows first, in order
    for c in np.unique(counts):
        rows = np.nonzero(counts == c)[0]
        idx = order[rows, :c]  # (G_c, c)
        out[rows] = average_rigid(mats[idx], axis=1)
    return out


def input_warnings(model, geom) -> list[str]:
    """Compare a sweep's fitted geometry with the training data ranges stored in the model."""
    td = getattr(model, "training_data", None) or {}
    d = geom.describe()
    out = []
    checks = (("network_pixel_mm", "network pixel size", "mm"), ("spacing_mm", "pixel spacing", "mm"),
              ("depth_mm", "frame height", "mm"), ("field_depth_mm", "imaging field depth", "mm"),
              ("field_width_mm", "fan width", "mm"))
    for key, what, unit in checks:
        rng = td.get(key)
        if not rng:
            continue
        lo, hi = float(rng[0]), float(rng[1])
        vals = np.ravel(d[key])
        if outside_range(vals, lo, hi):
            out.append(f"{what} {np.round(vals, 3).tolist()} {unit} is outside the training range "
                       f"[{lo:.3g}, {hi:.3g}] {unit}: the motion estimate may be biased")
    return out


def predict_windows(model, frames_pre_source, n_total: int, *, stride: int = 1, batch_size: int = 16,
                    chunk_frames: int = 256, progress=None):
    """Run ``model.predict`` over every window.

    Args:
        frames_pre_source: callable ``(a, b) -> (b - a, S, S)`` float32 preprocessed frames.
        n_total: T.

    Returns:
        (starts (K,), params (K, 6) mm/deg).
    """
    n = model.n_frames
    starts = window_starts(n_total, n, stride)
    out = np.empty((len(starts), 6))
    per_chunk = max(batch_size, (max(chunk_frames, n) - n) // stride + 1)
    done = 0
    if progress is not None:
        progress.stage("motion", total=len(starts))
    for c0 in range(0, len(starts), per_chunk):
        sel = starts[c0:c0 + per_chunk]
        a, b = int(sel[0]), int(sel[-1]) + n
        fr = frames_pre_source(a, b)
        win = np.lib.stride_tricks.sliding_window_view(fr, n, axis=0)  # (b-a-n+1, S, S, N)
        for b0 in range(0, len(sel), batch_size):
            s = sel[b0:b0 + batch_size] - a
            x = np.ascontiguousarray(np.moveaxis(win[s], -1, 1))[:, None]  # (B, 1, N, S, S)
            out[c0 + b0:c0 + b0 + len(s)] = model.predict(x)
            done += len(s)
            if progress is not None:
                progress.update(done, len(starts))
    return starts, out


def estimate_motion(model, sweep, *, stride: int = 1, batch_size: int = 16, progress=None,
                    chunk_frames: int = 256, geometry=None) -> MotionEstimate:
    """Estimate the (T-1) inter-frame motions of ``sweep`` with a :class:`MotionModel`.

    Args:
        model: from :func:`dc2core.checkpoint.load_motion_model`.
        sweep: a :class:`dc2core.sweep.Sweep` with T >= N frames.
        stride: window step in frames (1 = every window, as in training).
        batch_size: windows per forward pass.
        progress: optional :class:`dc2core.progress.Progress`.
        chunk_frames: frames preprocessed at a time (bounds memory).
        geometry: a precomputed :class:`PreprocessGeometry` (default: fitted on this sweep).

    Returns:
        :class:`MotionEstimate` whose ``details`` hold ``window_starts`` (K,) and ``window_params``
        (K, 6) mm/deg, each window's predicted mean motion.

    Raises:
        SweepError: fewer frames than the model's N.
        DC2Error: ``batch_size`` < 1.
    """
    n = model.n_frames
    sweep.require_frames(n, why=f"this motion model (N={n})")
    if batch_size < 1:
        raise DC2Error(f"batch_size must be >= 1, got {batch_size}")
    cfg = model.config.preprocess
    geom = geometry if geometry is not None else fit_preprocess(sweep, cfg)
    warnings = input_warnings(model, geom)
    starts, wp = predict_windows(model, lambda a, b: apply_preprocess(sweep.frames[a:b], geom, cfg),
                                 sweep.n_frames, stride=stride, batch_size=batch_size,
                                 chunk_frames=chunk_frames, progress=progress)
    motions = gap_motions(starts, wp, sweep.n_frames - 1, n)
    return MotionEstimate(params=matrix_to_params(motions), motions=motions, warnings=tuple(warnings),
                          details={"window_starts": starts, "window_params": wp})


def estimate_from_preprocessed(model, frames_pre: np.ndarray, *, stride: int = 1, batch_size: int = 16) -> np.ndarray:
    """(T, S, S) already preprocessed frames -> (T-1, 4, 4) motions (used by validation)."""
    t = frames_pre.shape[0]
    if t < model.n_frames:
        raise SweepError(f"needs at least {model.n_frames} frames, got {t}")
    starts, wp = predict_windows(model, lambda a, b: frames_pre[a:b], t, stride=stride, batch_size=batch_size)
    return gap_motions(starts, wp, t - 1, model.n_frames)


class LearnedEstimator:
    """A motion network behind the estimator protocol (:mod:`dc2core.estimators.base`).

    Args:
        model: a :class:`dc2core.checkpoint.MotionModel` (see :func:`dc2core.checkpoint.load_motion_model`).
        stride: window step in frames (1 = every window, as in training).
        batch_size: windows per forward pass.
    """

    kind = "learned"

    def __init__(self, model, *, stride: int = 1, batch_size: int = 16):
        if stride < 1:
            raise DC2Error(f"stride must be >= 1, got {stride}")
        if batch_size < 1:
            raise DC2Error(f"batch_size must be >= 1, got {batch_size}")
        self.model, self.stride, self.batch_size = model, int(stride), int(batch_size)
        self._torch = None  # a torch copy of an ONNX Runtime model, for long sweeps (_model_for)
        self.last_backend = None  # the model the last predict ran, when not self.model

    @property
    def n_frames(self) -> int:
        return self.model.n_frames

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        return estimate_motion(self._model_for(sweep), sweep, stride=self.stride, batch_size=self.batch_size,
                               progress=progress)

    def _model_for(self, sweep):
        """The network to run on ``sweep``. An ONNX Runtime model saves torch's import (about 1 s
        here) but runs this 3-D network's grouped convolutions about 3.5 ms a window slower than
        torch's channels-last kernels (docs/benchmarks.md, "DC2-Net speed"): past
        :data:`TORCH_PAYS_WINDOWS` windows torch is faster, and is loaded once (unless
        ``DC2_BACKEND=onnx``)."""
        from ..onnx_inference import backend_choice

        m = self.model
        self.last_backend = None
        if getattr(m, "backend", "torch") != "onnxruntime" or backend_choice() == "onnx" or m.path is None:
            return m
        windows = max(0, (sweep.n_frames - m.n_frames) // self.stride + 1)
        if windows <= TORCH_PAYS_WINDOWS:
            return m
        if self._torch is None:
            from ..checkpoint import load_motion_model

            self._torch = load_motion_model(m.path, device="cpu")
            self._torch.backend_note = (f"{windows} windows: torch's kernels are faster than ONNX Runtime's for "
                                        f"this network past {TORCH_PAYS_WINDOWS}")
        self.last_backend = self._torch
        return self._torch

    def describe(self) -> dict:
        """The model file, preset, method, N, S and the data it was trained on."""
        from ..checkpoint import BUNDLED

        m = self.model
        cfg, prov = m.config, m.provenance or {}
        return {
            "kind": self.kind,
            "path": str(m.path) if m.path else None,
            "bundled": m.path is not None and Path(m.path).resolve() == BUNDLED.resolve(),
            "preset": getattr(cfg, "preset", None),
            "method": cfg.model.method,
            "n_frames": cfg.model.n_frames,
            "size": cfg.model.size,
            "stride": self.stride,
            "trained_on": prov.get("data"),
            "trained": prov.get("date"),
            "backend": getattr(self.last_backend or m, "backend", "torch"),
            **({"backend_note": (self.last_backend or m).backend_note}
               if getattr(self.last_backend or m, "backend_note", None) else {}),
        }
