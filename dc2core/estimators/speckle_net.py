"""A learned out-of-plane model on native-resolution speckle (``kind = "speckle-net"``; issue #13).

The hybrid estimator (:mod:`dc2core.estimators.hybrid`) turns each patch's Pearson correlation
into an elevational distance with curves calibrated on one probe. This estimator keeps its
frame of work and replaces that one step with a small network that *sees* the speckle:

1. **In-plane** (tx, ty, az) by rigid registration, exactly as the hybrid
   (:mod:`dc2core.estimators.registration`).
2. **Patch pairs at (close to) native resolution.** The hybrid's grid of ``n_depths`` x
   ``n_lateral`` patches of ``patch_mm`` (:func:`~dc2core.estimators.decorrelation.patch_grid`),
   each resampled to ``patch_px`` x ``patch_px`` pixels (5 mm on 24 pixels: 0.21 mm a pixel, the
   simulator's native 0.20 mm and finer than the speckle), from frame ``a`` and from frame ``b``
   warped into ``a``'s frame with the registration (:func:`compensated_patch_pairs`).
3. **Per-patch distance with its variance.** :class:`SpeckleNet` reads each pair (channels
   ``a``, ``b``, ``a * b``, ``(a - b)^2`` of the patches standardised one by one) with the
   patch's position (depth and lateral mm) and the pixel spacing, and a context vector pooled
   over all patches of the same pair of frames (what the other depths say: the beam's profile);
   it outputs the mean elevational distance ``|z|`` of the patch centre and the variance of
   that estimate (trained with a Gaussian negative log-likelihood against the tracked
   distance). Because the network sees the in-plane speckle size (the pulse length and the
   lateral beam width), it can relate decorrelation to the beam across probes, which a curve
   of correlation alone cannot.
4. **Plane, sign and reversals** as the hybrid: the MAP plane through the signed distances
   with the training (or calibration) motion's prior, the dominant direction of the training
   sweeps, and the turns found from frames further apart (the same network on pairs
   ``c - k``, ``c + k``; it was trained on separations of 1 to 8 frames). The direction
   sequence is scored as a whole against every such pair
   (:func:`~.decorrelation.sequence_signs`, :attr:`SpeckleNetEstimator.turn_model`).

The network is trained by ``dc2 train-speckle`` on tracked sweeps of many simulated probes
(:mod:`dc2core.training.speckle`) and adapted to a user's probe by ``dc2 calibrate --base
MODEL.json`` (a few epochs of fine-tuning on the user's tracked sweeps, then the sign, prior and
uncertainty refitted on them). Stored as ``MODEL.json`` (the settings, the statistics and the
file name of the weights) beside ``MODEL.safetensors`` (the network), whose SHA-256 the JSON
records.
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DC2Error, FileFormatError
from ..trust import outside_range
from .base import MotionEstimate
from .decorrelation import PatchGrid, patch_grid, reversal_signs, sequence_signs, turn_costs
from .hybrid import HybridEstimator
from .registration import params_to_warp, register_sweep, sweep_field

__all__ = ["SpeckleNetEstimator", "compensated_patch_pairs", "patch_features", "build_network", "SEPARATIONS",
           "N_FEATURES"]

#: Frame separations the network is trained on: neighbours (1) and the reversal test's pairs
#: ``c - k``, ``c + k`` for ``k = 1 .. 4``.
SEPARATIONS = (1, 2, 4, 6, 8)
#: The turn tests a model may use (:attr:`SpeckleNetEstimator.turn_model`).
TURN_MODELS = ("sequence", "local")
#: With the sequence turn test and :attr:`SpeckleNetEstimator.ends_forwards`, ending the sweep going
#: back costs as much as this many turns: unlikely, not impossible (a sweep that truly ends with
#: a stretch back is then not turned round at its weakest turn; docs/evaluation.md).
END_TURNS = 3.0
#: Per-patch scalar inputs: depth, lateral position (mm / 50), pixel spacing (mm / 0.2), correlation.
N_FEATURES = 5


def _sample_matrix(r: int, c: int, size: tuple[int, int], px: int) -> np.ndarray:
    """(3, 3) map from output pixels of a ``px`` x ``px`` patch to source pixels (col, row) of the
    ``size`` patch whose first pixel is (r, c)."""
    ph, pw = size
    fx, fy = pw / px, ph / px
    return np.array([[fx, 0.0, c + 0.5 * fx - 0.5], [0.0, fy, r + 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])


def compensated_patch_pairs(a, b, warp, grid: PatchGrid, px: int) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2, px, px) float32 patches of ``a`` and of ``b`` resampled into ``a``'s frame, each
    standardised (zero mean, unit std; a flat patch stays 0), and (P,) their Pearson correlation
    (NaN for a flat patch). ``warp``: the (2, 3) pixel warp ``A`` with ``b(q) = a(A q)``."""
    import cv2

    inv = np.linalg.inv(np.vstack([warp, [0.0, 0.0, 1.0]]))
    a32, b32 = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    out = np.empty((len(grid.top_left), 2, px, px), np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for k, (r, c) in enumerate(grid.top_left):
        m = _sample_matrix(int(r), int(c), grid.size, px)
        out[k, 0] = cv2.warpAffine(a32, m[:2], (px, px), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        out[k, 1] = cv2.warpAffine(b32, (inv @ m)[:2], (px, px), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    out -= out.mean(axis=(2, 3), keepdims=True)
    sd = out.std(axis=(2, 3), keepdims=True)
    flat = (sd <= 1e-3).any(axis=1)[:, 0, 0]
    out /= np.maximum(sd, 1e-3)
    out[flat] = 0.0
    rho = (out[:, 0] * out[:, 1]).mean(axis=(1, 2)).astype(np.float64)
    rho[flat] = np.nan
    return out, rho


def patch_features(grid: PatchGrid, spacing, rho, *, positions: bool = True) -> np.ndarray:
    """(..., P, N_FEATURES) float32 scalar inputs of every patch (``rho``: (..., P)); without
    ``positions`` the depth and lateral inputs are 0 (an ablation)."""
    rho = np.asarray(rho, float)
    on = 1.0 if positions else 0.0
    base = np.concatenate([on * grid.centre_mm[:, [1]] / 50.0, on * grid.centre_mm[:, [0]] / 50.0,
                           np.broadcast_to(np.asarray(spacing, float)[None, :] / 0.2, (len(grid.band), 2))], 1)
    base = np.broadcast_to(base, rho.shape + (4,))
    return np.concatenate([base, np.nan_to_num(rho, nan=0.0)[..., None]], -1).astype(np.float32)


def build_network(patch_px: int = 24, width: int = 32, context: bool = True):
    """The :class:`SpeckleNet` torch module (torch imported here, not at module import)."""
    import torch
    from torch import nn

    class SpeckleNet(nn.Module):
        """Per-patch elevational distance and its log-variance from a compensated patch pair.

        Input: ``pairs`` (B, P, 2, px, px), ``feats`` (B, P, N_FEATURES), ``mask`` (B, P) of the
        patches present. Output: (B, P) distance mm (softplus) and (B, P) log-variance mm^2.
        """

        def __init__(self):
            super().__init__()
            w = width
            self.conv = nn.Sequential(
                nn.Conv2d(4, w // 2, 3, padding=1), nn.ReLU(),
                nn.Conv2d(w // 2, w, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(w, 2 * w, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(2 * w, 2 * w, 3, stride=2, padding=1), nn.ReLU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.embed = nn.Sequential(nn.Linear(2 * w + N_FEATURES, 2 * w), nn.ReLU())
            self.context = context
            self.head = nn.Sequential(nn.Linear(2 * w * (2 if context else 1) + N_FEATURES, 2 * w), nn.ReLU(),
                                      nn.Linear(2 * w, 2))

        def forward(self, pairs, feats, mask):
            b, p = pairs.shape[:2]
            x = pairs.reshape(b * p, 2, pairs.shape[-2], pairs.shape[-1])
            a, c = x[:, :1], x[:, 1:]
            x = torch.cat([a, c, a * c, (a - c) ** 2], 1)
            f = feats.reshape(b * p, -1)
            h = self.embed(torch.cat([self.conv(x), f], 1)).reshape(b, p, -1)
            m = mask.to(h.dtype)[..., None]
            parts = [h]
            if self.context:
                ctx = (h * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp(min=1.0)
                parts.append(ctx.expand_as(h))
            out = self.head(torch.cat(parts + [feats], -1))
            return nn.functional.softplus(out[..., 0]) + 1e-3, out[..., 1].clamp(-12.0, 6.0)

    return SpeckleNet()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class SpeckleNetEstimator(HybridEstimator):
    """Registration in-plane + a learned per-patch distance out-of-plane (module docstring).

    Attributes (beyond :class:`HybridEstimator`'s, whose curves it does not use):
        patch_px: pixels a side of the network's patches.
        width: the network's width; context: whether it pools a context over the patches;
        positions: whether it is told each patch's depth and lateral position.
        ends_forwards: the turn test's direction sequence must end going forwards (every
            reversal is a stretch going back that returns): a turn seen without its return (a stop
            with a wiggle, a reversal of one or two frames) then no longer reverses the rest of
            the sweep. Set on dev sweeps (docs/results.md, "Cross-probe: the speckle-net"). With
            the sequence test it is a cost of :data:`END_TURNS` turns rather than a rule.
        turn_model: how the turn test finds the direction of every gap: ``"sequence"`` (the
            default since 2026-12-24) scores the whole direction sequence against every pair of
            frames ``c - k``, ``c + k`` (:func:`~.decorrelation.sequence_signs`: turns a frame or
            two apart are found); ``"local"`` tests each frame alone, a turn only at a local
            maximum of its evidence (:func:`~.decorrelation.reversal_signs`; what model files
            written before it, without the key, get).
        compensate: whether frame ``b`` is warped into ``a``'s frame with the registration before
            the patches are cut (False: the same pixels of both frames; an ablation).
        weights: the network's state dict (numpy arrays) once loaded or trained.
        weights_file: the ``.safetensors`` the JSON names (relative to the JSON's folder).
        weights_sha256: its SHA-256 as recorded when saved.
        reach_mm: the largest distance of frames ``c - k``, ``c + k`` the reversal test trusts.
        depth_scale: per depth row, the factor on the network's distance (its std too) that makes
            the mean distance match the tracked one on calibration sweeps (empty: 1 everywhere).
            The elevational beam width of an unseen probe is not in its images (at one wavelength
            it still depends on the lens's aperture and focus), so an uncalibrated network is off
            by a factor per depth; ``dc2 calibrate`` measures it.
    """

    patch_px: int = 24
    width: int = 32
    context: bool = True
    weights: dict | None = field(default=None, repr=False)
    weights_file: str | None = None
    weights_sha256: str | None = None
    reach_mm: float = 1.5
    depth_scale: list = field(default_factory=list)
    positions: bool = True
    compensate: bool = True
    ends_forwards: bool = True
    turn_model: str = "sequence"
    kind = "speckle-net"

    def __post_init__(self):
        super().__post_init__()
        if self.turn_model not in TURN_MODELS:
            raise DC2Error(f"speckle-net: turn_model must be one of {TURN_MODELS}, got {self.turn_model!r}")
        self._net = None
        self._session = None  # the ONNX Runtime session of the export beside the weights, once opened
        self._weights_path = None  # the .safetensors it was loaded from (None: trained in this process)
        self.backend, self.backend_note = "torch", None

    # -- the network -------------------------------------------------------------------------
    def network(self):
        """The torch module with :attr:`weights` loaded (built once)."""
        if self._net is None:
            import torch

            if self.weights is None:
                raise DC2Error("SpeckleNetEstimator: no network weights (train it with dc2 train-speckle, or load a "
                               "model file)")
            net = build_network(self.patch_px, self.width, self.context)
            net.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in self.weights.items()})
            net.eval()
            self._net = net
        return self._net

    def copy(self) -> "SpeckleNetEstimator":
        """An independent copy (its own weights; calibration changes only the copy)."""
        import copy

        c = copy.copy(self)
        c.weights = None if self.weights is None else {k: np.array(v, copy=True) for k, v in self.weights.items()}
        c.provenance = copy.deepcopy(self.provenance)
        c._net, c._session, c._weights_path = None, None, None  # a copy's weights will change: torch
        c.backend, c.backend_note = "torch", None
        return c

    def set_weights(self, state_dict) -> None:
        self.weights = {k: v.detach().cpu().numpy().copy() for k, v in state_dict.items()}
        self._net, self._session, self._weights_path = None, None, None

    def _onnx(self):
        """The ONNX Runtime session of the export beside the loaded weights (``MODEL.onnx``, made
        by :meth:`save`), or None (no export, a stale one, no weights file, or torch chosen:
        ``DC2_BACKEND``, docs/model.md); :attr:`backend` says which runs."""
        if self._session is None and self._weights_path is not None:
            from ..onnx_inference import session_or_reason

            sess, why = session_or_reason(self._weights_path, "cpu")
            self._session = sess if sess is not None else False
            self.backend, self.backend_note = ("onnxruntime", None) if sess is not None else ("torch", why)
        return self._session or None

    def distances(self, pairs, feats, mask=None, *, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(distance mm, variance mm^2) of (..., P, 2, px, px) patch pairs; NaN where a patch is flat
        (its correlation feature NaN is passed as ``mask`` False). ONNX Runtime runs the network
        when its export is usable (:meth:`_onnx`), else torch."""
        lead = pairs.shape[:-4]
        p = pairs.shape[-4]
        x = np.asarray(pairs, np.float32).reshape(-1, p, 2, self.patch_px, self.patch_px)
        f = np.asarray(feats, np.float32).reshape(-1, p, N_FEATURES)
        m = np.ones(x.shape[:2], bool) if mask is None else np.asarray(mask, bool).reshape(-1, p)
        d = np.full(m.shape, np.nan)
        v = np.full(m.shape, np.nan)
        sess = self._onnx()
        if sess is not None:
            for s in range(0, len(x), batch):
                mu, lv = sess.run(None, {"pairs": x[s:s + batch], "feats": f[s:s + batch], "mask": m[s:s + batch]})
                d[s:s + batch], v[s:s + batch] = mu, np.exp(lv)
        else:
            import torch

            from ..runtime import setup_torch

            setup_torch()
            net = self.network()
            with torch.inference_mode():
                for s in range(0, len(x), batch):
                    mu, lv = net(torch.from_numpy(x[s:s + batch]), torch.from_numpy(f[s:s + batch]),
                                 torch.from_numpy(m[s:s + batch]))
                    d[s:s + batch], v[s:s + batch] = mu.numpy(), np.exp(lv.numpy())
        d[~m], v[~m] = np.nan, np.nan
        return d.reshape(lead + (p,)), v.reshape(lead + (p,))

    def _scaled(self, d, v, grid: PatchGrid):
        """``d``, ``v`` (..., P) with :attr:`depth_scale` applied by each patch's depth row."""
        if not self.depth_scale:
            return d, v
        s = np.asarray(self.depth_scale, float)[np.minimum(grid.band, len(self.depth_scale) - 1)]
        return d * s, v * s ** 2

    # -- measurements ------------------------------------------------------------------------
    def measure(self, sweep, *, progress=None) -> dict:
        """Registration, patch pairs and the network's distances of every gap and of the reversal
        test's pairs: ``inplane`` (T-1, 3), ``d``/``v`` (T-1, P), ``dd``/``vv`` (T-2, K, P) (NaN for
        pairs beyond :attr:`reach_mm`), ``rho`` (T-1, P), the grid and the registration's ``failed``
        gaps."""
        sweep.require_frames(2, why="motion estimation")
        fld = sweep_field(sweep)
        grid = patch_grid(fld, sweep.spacing, n_depths=self.n_depths, n_lateral=self.n_lateral,
                          patch_mm=self.patch_mm)
        reg = register_sweep(sweep.frames, sweep.spacing, fld, self.registration, progress=progress)
        warps = np.stack([np.vstack([params_to_warp(*p, sweep.spacing), [0.0, 0.0, 1.0]]) if self.compensate
                          else np.eye(3) for p in reg["params"]])
        f = sweep.frames
        g = len(warps)
        gaps = [compensated_patch_pairs(f[i], f[i + 1], warps[i][:2], grid, self.patch_px) for i in range(g)]
        pairs = np.stack([x for x, _ in gaps])
        rho = np.stack([r for _, r in gaps])
        out = {"inplane": reg["params"], "rho": rho, "grid": grid, "failed": reg["failed"]}
        feats = patch_features(grid, sweep.spacing, rho, positions=self.positions)
        out["d"], out["v"] = self._scaled(*self.distances(pairs, feats, np.isfinite(rho)), grid)
        k_max = self.turn_frames if self.detect_reversals else 0
        n_c = max(g - 1, 0)
        pp = np.zeros((n_c, k_max, len(grid.band), 2, self.patch_px, self.patch_px), np.float32)
        pr = np.full((n_c, k_max, len(grid.band)), np.nan)
        csum = np.concatenate([np.zeros((1, len(grid.band))), np.cumsum(np.nan_to_num(out["d"]), axis=0)])
        todo = []
        for c in range(1, g if k_max else 1):
            for k in range(1, k_max + 1):
                if c - k < 0 or c + k > g:
                    break
                if (csum[c + k] - csum[c - k]).min() > self.reach_mm:
                    break  # beyond the reach at every patch: the reversal test ignores these pairs
                todo.append((c, k))
        for c, k in todo:
            a = np.linalg.multi_dot([np.eye(3)] + list(warps[c - k:c + k]))
            pp[c - 1, k - 1], pr[c - 1, k - 1] = compensated_patch_pairs(f[c - k], f[c + k], a[:2], grid, self.patch_px)
        if n_c and k_max:
            out["dd"], out["vv"] = np.full(pr.shape, np.nan), np.full(pr.shape, np.nan)
            if todo:
                ci, ki = np.array(todo).T - 1
                feats = patch_features(grid, sweep.spacing, pr[ci, ki], positions=self.positions)
                dd, vv = self._scaled(*self.distances(pp[ci, ki], feats, np.isfinite(pr[ci, ki])), grid)
                out["dd"][ci, ki], out["vv"][ci, ki] = dd, vv
        else:
            out["dd"] = out["vv"] = np.zeros((n_c, k_max, len(grid.band)))
        return out

    def _gap_distances(self, meas):
        return meas["d"], meas["v"]  # the network's, measured once in :meth:`measure`

    def _signs(self, d, meas) -> np.ndarray:
        n = d.shape[0]
        if not (self.detect_reversals and n > 1 and meas["dd"].shape[1] > 0):
            return np.full(n, self.sign)
        if self.turn_model == "sequence":
            end = END_TURNS * self.reversal_penalty if self.ends_forwards else 0.0
            return self.sign * sequence_signs(d, meas["dd"], meas["vv"], max_mm=self.reach_mm,
                                              penalty=self.reversal_penalty, back_cost=self.back_cost,
                                              end_back_cost=end, d_var=meas["v"])
        end = math.inf if self.ends_forwards else 0.0
        on, back = turn_costs(d, meas["dd"], meas["vv"], max_mm=self.reach_mm)
        return self.sign * reversal_signs(on, back, penalty=self.reversal_penalty, back_cost=self.back_cost,
                                          end_back_cost=end)

    _fallback_from = "training (or calibration) sweeps'"

    def predict(self, sweep, *, progress=None, measured=None) -> MotionEstimate:
        """Motion of every gap [mm, deg] with its per-gap std (module docstring)."""
        meas = measured if measured is not None else self.measure(sweep, progress=progress)
        return self._motion_estimate(meas, sweep, patch_distance_mm=meas["d"])

    def input_warnings(self, sweep) -> list[str]:
        """What the sweep's pixel spacing alone says, before any motion is measured (the same
        warnings :meth:`predict` gives for it): a blend leaves its optional member out on them."""
        return self._probe_warnings(sweep)

    def _probe_warnings(self, sweep) -> list[str]:
        cal = (self.provenance.get("calibration") or {}).get("pixel_spacing_mm")
        if cal and not np.allclose(sweep.spacing, cal, rtol=0.05):
            return [f"speckle-net: this sweep's pixel spacing {tuple(round(float(v), 4) for v in sweep.spacing)} mm "
                    f"differs from the calibration's {tuple(cal)} mm: the model was adapted to another probe or "
                    "depth setting"]
        if cal:
            return []
        # uncalibrated: the pixel size of the training sweeps, with the margins of every range check
        # (trust.outside_range). The network reads native pixels: coarser ones do not resolve the
        # speckle it learned from (a 59 % drift rate on 0.33-0.51 mm pixels, docs/results-uncalibrated.md).
        rng = self.provenance.get("pixel_spacing_mm_range")
        if rng and len(rng) == 2:
            lo, hi = float(rng[0]), float(rng[1])
            sp = [float(v) for v in sweep.spacing]
            if outside_range(sp, lo, hi):
                return [f"speckle-net: pixel spacing {[round(v, 3) for v in sp]} mm is outside the training range "
                        f"[{lo:.3g}, {hi:.3g}] mm: the motion estimate may be biased (calibrate it on your probe: "
                        "dc2 calibrate --base)"]
        return []

    # -- statistics of the training / calibration sweeps -------------------------------------
    def fit_statistics(self, true_params, measured) -> "SpeckleNetEstimator":
        """The sign, prior, fallback and uncertainty from tracked sweeps' true (T-1, 6) motion and
        their :meth:`measure` results (the network is left as it is)."""
        from ..geometry import params_to_matrix

        coefs, centre = [], []
        for p, meas in zip(true_params, measured):
            rel = params_to_matrix(p)
            g = meas["grid"]
            pts = np.concatenate([g.centre_mm, np.zeros((len(g.band), 1)), np.ones((len(g.band), 1))], 1)
            coefs.append(rel[:, 2, [3, 0, 1]])
            centre.append(np.einsum("tj,pj->tp", rel[:, 2, :], pts).mean(1))  # the patches' mean elevation
        self._fit_motion(true_params, coefs, centre)
        self._fit_uncertainty(true_params, measured)
        return self

    def fit(self, train_sweeps, *, measured=None):
        raise DC2Error("a speckle-net estimator is trained by dc2 train-speckle and adapted by dc2 calibrate --base")

    # -- files -------------------------------------------------------------------------------
    def describe(self) -> dict:
        self._onnx()
        return {"kind": self.kind, "n_depths": self.n_depths, "n_lateral": self.n_lateral, "patch_mm": self.patch_mm,
                "patch_px": self.patch_px, "weights": self.weights_file, "backend": self.backend,
                "backend_note": self.backend_note, "sign": self.sign,
                "sign_agreement": self.sign_agreement, "turn_model": self.turn_model, "provenance": self.provenance}

    def to_dict(self) -> dict:
        d = super().to_dict()
        for k in ("curves", "skip_curves", "debias", "smooth_gaps", "noise_floor"):  # the hybrid's, unused here
            d.pop(k, None)
        d.update({"kind": self.kind, "patch_px": self.patch_px, "width": self.width, "context": self.context,
                  "weights": self.weights_file, "weights_sha256": self.weights_sha256, "reach_mm": self.reach_mm,
                  "depth_scale": list(self.depth_scale),
                  "positions": self.positions, "compensate": self.compensate,
                  "ends_forwards": self.ends_forwards, "turn_model": self.turn_model})
        band = getattr(self, "uncertainty", None)
        if band is not None:  # the drift band dc2 calibrate fitted (dc2core.uncertainty; read by load_estimator)
            d["uncertainty"] = band.to_dict()
        return d

    def save(self, path) -> Path:
        """Write ``path`` (.json), the network beside it (``<stem>.safetensors``) and its ONNX export
        (``<stem>.onnx``): all three to temporary files first, renamed into place only when every
        one is written (an error leaves none of them half-made)."""
        import json

        from safetensors.numpy import save_file

        from ..onnx_inference import onnx_companion

        path = Path(path)
        if self.weights is None:
            raise DC2Error("SpeckleNetEstimator.save: no network weights to save")
        wpath = path.with_suffix(".safetensors")
        opath = onnx_companion(wpath)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmps = {final: final.with_name("." + final.name + ".partial") for final in (wpath, opath, path)}
        try:
            save_file({k: np.ascontiguousarray(v) for k, v in self.weights.items()}, str(tmps[wpath]))
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmps[wpath], 0o666 & ~umask)  # as an ordinary file (the writer's temporary file is private)
            self.weights_file, self.weights_sha256 = wpath.name, _sha256(tmps[wpath])
            self.export_onnx(tmps[wpath], out=tmps[opath], source_name=wpath.name)
            tmps[path].write_text(json.dumps(self.to_dict(), indent=2))
            for final, tmp in tmps.items():
                tmp.replace(final)
        finally:
            for tmp in tmps.values():
                tmp.unlink(missing_ok=True)
        return path

    def export_onnx(self, wpath, *, out=None, source_name: str | None = None) -> Path:
        """Write the ONNX export of :attr:`weights` (``<weights>.onnx`` beside the weights file
        ``wpath``, or ``out``), recording ``wpath``'s SHA-256: what inference on a CPU runs (ONNX
        Runtime, no torch import; the same motion as torch to 1e-5, tests/estimators/test_speckle_net.py)."""
        import torch

        from ..onnx_inference import onnx_companion, write_export

        net = build_network(self.patch_px, self.width, self.context)
        net.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in self.weights.items()})
        example = (torch.zeros(2, 12, 2, self.patch_px, self.patch_px), torch.zeros(2, 12, N_FEATURES),
                   torch.ones(2, 12, dtype=torch.bool))
        dyn = {"pairs": {0: "batch", 1: "patches"}, "feats": {0: "batch", 1: "patches"},
               "mask": {0: "batch", 1: "patches"}, "d": {0: "batch", 1: "patches"}, "lv": {0: "batch", 1: "patches"}}
        return write_export(net.eval(), example, ["pairs", "feats", "mask"], ["d", "lv"], dyn, wpath, "dc2-speckle-net",
                            out if out is not None else onnx_companion(wpath), source_name=source_name)

    @classmethod
    def from_dict(cls, d: dict, *, folder=None) -> "SpeckleNetEstimator":
        from safetensors.numpy import load_file

        from .registration import RegistrationConfig

        keys = ("n_depths", "n_lateral", "patch_mm", "patch_px", "width", "context", "weights", "sign",
                "sign_agreement", "prior_mean", "prior_cov", "fallback", "spread", "inplane_rms", "plane_scale",
                "reach_mm")
        missing = [k for k in keys if k not in d]
        if missing:
            raise DC2Error(f"a speckle-net model needs the keys {keys}, missing {missing}")
        wpath = Path(folder or ".") / str(d["weights"])
        if not wpath.is_file():
            raise FileFormatError("the speckle-net model's network file is missing", path=wpath)
        if d.get("weights_sha256") and _sha256(wpath) != d["weights_sha256"]:
            raise FileFormatError("the network file's SHA-256 differs from the one its model JSON records (replaced "
                                  "or corrupt)", path=wpath)
        try:
            weights = load_file(str(wpath))
        except Exception as e:  # safetensors raises its own error types
            raise FileFormatError(f"cannot read the speckle-net network: {e}", path=wpath) from e
        m = cls(registration=RegistrationConfig.from_dict(d.get("registration")),
                provenance=dict(d.get("provenance") or {}), detect_reversals=bool(d.get("detect_reversals", True)),
                reversal_penalty=float(d.get("reversal_penalty", 10.0)), back_cost=float(d.get("back_cost", 0.3)),
                turn_frames=int(d.get("turn_frames", 4)), weights=weights, weights_file=str(d["weights"]),
                weights_sha256=d.get("weights_sha256"),
                depth_scale=[float(v) for v in d.get("depth_scale") or []], positions=bool(d.get("positions", True)),
                compensate=bool(d.get("compensate", True)), ends_forwards=bool(d.get("ends_forwards", True)),
                turn_model=str(d.get("turn_model", "local")),
                **{k: d[k] for k in keys if k != "weights"})
        m._weights_path = wpath
        return m
