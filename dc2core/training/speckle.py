"""Training and calibration of the speckle-net estimator (:mod:`dc2core.estimators.speckle_net`).

- :func:`patch_samples`: the training samples of one tracked sweep: for every frame pair
  ``(i, i + s)``, ``s`` in :data:`~dc2core.estimators.speckle_net.SEPARATIONS`, the compensated
  patch pairs (registration in-plane, as at inference), their scalar features, and the tracked
  elevational distance ``|z|`` of every patch centre.
- :func:`train_network`: fit the network's per-patch distance and variance with a Gaussian
  negative log-likelihood (plus a squared-error term that keeps the mean honest early on).
- :func:`train_speckle`: ``dc2 train-speckle``: samples of many tracked sweeps, the network, then
  the sign, prior, reach and uncertainty measured on the training sweeps.
- :func:`calibrate_speckle`: ``dc2 calibrate --base SPECKLE.json``: a few epochs of fine-tuning
  on the user's tracked sweeps, then those statistics refitted on them.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import DC2Error

__all__ = ["PatchSamples", "patch_samples", "train_network", "train_speckle", "calibrate_speckle", "speckle_drift_band",
           "measure_unscaled"]


@dataclass
class PatchSamples:
    """Samples of one or more sweeps: ``pairs`` (N, P, 2, px, px) float16, ``feats`` (N, P, F),
    ``mask`` (N, P), ``target`` (N, P) |z| mm, ``sep`` (N,) frame separation, ``sweep`` (N,) index."""

    pairs: np.ndarray
    feats: np.ndarray
    mask: np.ndarray
    target: np.ndarray
    sep: np.ndarray
    sweep: np.ndarray

    @classmethod
    def concat(cls, parts: list["PatchSamples"]) -> "PatchSamples":
        p = max(x.pairs.shape[1] for x in parts)

        def pad(a, fill=0):
            if a.shape[1] == p:
                return a
            w = [(0, 0), (0, p - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
            return np.pad(a, w, constant_values=fill)

        return cls(*(np.concatenate([pad(getattr(x, k), False if k == "mask" else 0) for x in parts])
                     for k in ("pairs", "feats", "mask", "target")),
                   np.concatenate([x.sep for x in parts]), np.concatenate([x.sweep for x in parts]))

    def __len__(self):
        return len(self.sep)


def patch_samples(sweep, est, *, index: int = 0, separations=None, max_starts: int | None = None,
                  rng=None) -> PatchSamples:
    """The samples of one tracked ``sweep`` for the estimator ``est``'s grid and registration:
    every pair of neighbouring frames, and of frames further apart at most ``max_starts`` pairs
    per separation (drawn at random; all when None)."""
    from ..estimators.classical import training_params
    from ..estimators.decorrelation import patch_grid
    from ..estimators.registration import params_to_warp, register_sweep, sweep_field
    from ..estimators.speckle_net import SEPARATIONS, compensated_patch_pairs, patch_features

    training_params(sweep)  # tracked, >= 2 frames
    seps = tuple(separations or SEPARATIONS)
    fld = sweep_field(sweep)
    grid = patch_grid(fld, sweep.spacing, n_depths=est.n_depths, n_lateral=est.n_lateral, patch_mm=est.patch_mm)
    reg = register_sweep(sweep.frames, sweep.spacing, fld, est.registration)
    warps = [np.vstack([params_to_warp(*p, sweep.spacing), [0.0, 0.0, 1.0]]) if est.compensate else np.eye(3)
             for p in reg["params"]]
    poses = np.asarray(sweep.poses, float)
    pts = np.concatenate([grid.centre_mm, np.zeros((len(grid.band), 1)), np.ones((len(grid.band), 1))], 1)
    rng = rng or np.random.default_rng(index)
    pairs, rhos, targets, sep_of = [], [], [], []
    t = sweep.n_frames
    for s in seps:
        starts = np.arange(0, t - s)
        if s > 1 and max_starts is not None and len(starts) > max_starts:  # neighbours: every gap
            starts = np.sort(rng.choice(starts, max_starts, replace=False))
        for i in starts:
            a = np.linalg.multi_dot([np.eye(3)] + warps[i:i + s]) if s > 1 else warps[i]
            x, rho = compensated_patch_pairs(sweep.frames[i], sweep.frames[i + s], a[:2], grid, est.patch_px)
            rel = np.linalg.inv(poses[i]) @ poses[i + s]
            pairs.append(x.astype(np.float16))
            rhos.append(rho)
            targets.append(np.abs(pts @ rel[2]))
            sep_of.append(s)
    rho = np.stack(rhos)
    return PatchSamples(pairs=np.stack(pairs), feats=patch_features(grid, sweep.spacing, rho, positions=est.positions),
                        mask=np.isfinite(rho),
                        target=np.stack(targets).astype(np.float32), sep=np.array(sep_of),
                        sweep=np.full(len(sep_of), index))


def _nll(mu, lv, t, m, mse_weight: float):
    import torch

    m = m.to(mu.dtype)
    per = 0.5 * (lv + (mu - t) ** 2 / torch.exp(lv)) + mse_weight * (mu - t) ** 2
    return (per * m).sum() / m.sum().clamp(min=1.0)


def train_network(est, train: PatchSamples, val: PatchSamples | None = None, *, epochs: int = 8, lr: float = 2e-3,
                  batch: int = 64, seed: int = 0, mse_weight: float = 1.0, init: bool = False, progress=None,
                  log=None) -> dict:
    """Fit ``est``'s network on ``train`` (from its current weights with ``init``, else anew);
    keeps the weights of the epoch with the lowest validation loss (the last without ``val``).

    Returns:
        per-epoch history: train loss, validation loss and validation mean absolute error (mm).
    """
    import torch

    from ..estimators.speckle_net import build_network

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if init:
        net = est.network()
        net.train()
    else:
        net = build_network(est.patch_px, est.width, est.context)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps = epochs * max(1, int(np.ceil(len(train) / batch)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)

    def tensors(data: PatchSamples, idx):
        return (torch.from_numpy(data.pairs[idx].astype(np.float32)), torch.from_numpy(data.feats[idx]),
                torch.from_numpy(data.mask[idx]), torch.from_numpy(data.target[idx]))

    def evaluate(data: PatchSamples):
        """(loss, mean absolute error mm, the same of neighbouring frames only)."""
        net.eval()
        tot, n, err, err1, n1 = 0.0, 0, 0.0, 0.0, 0
        with torch.inference_mode():
            for s in range(0, len(data), 256):
                idx = np.arange(s, min(s + 256, len(data)))
                x, f, m, t = tensors(data, idx)
                mu, lv = net(x, f, m)
                k = int(m.sum())
                tot += float(_nll(mu, lv, t, m, mse_weight)) * k
                e = (mu - t).abs() * m
                err += float(e.sum())
                one = torch.from_numpy(data.sep[idx] == 1)
                err1 += float(e[one].sum())
                n1 += int(m[one].sum())
                n += k
        net.train()
        return tot / max(n, 1), err / max(n, 1), err1 / max(n1, 1)

    history, best, best_state = [], np.inf, None
    if progress is not None:
        progress.stage("train", total=epochs)
    for ep in range(epochs):
        order = rng.permutation(len(train))
        tl, nb = 0.0, 0
        for s in range(0, len(order), batch):
            x, f, m, t = tensors(train, order[s:s + batch])
            mu, lv = net(x, f, m)
            loss = _nll(mu, lv, t, m, mse_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tl += float(loss.detach())
            nb += 1
        row = {"epoch": ep + 1, "train_loss": tl / max(nb, 1)}
        if val is not None and len(val):
            row["val_loss"], row["val_mae_mm"], row["val_mae_neighbours_mm"] = evaluate(val)
            if row["val_loss"] < best:
                best, best_state = row["val_loss"], {k: v.detach().clone() for k, v in net.state_dict().items()}
        history.append(row)
        if log is not None:
            log(row)
        if progress is not None:
            progress.update(ep + 1, epochs)
    net.eval()
    est.set_weights(best_state if best_state is not None else net.state_dict())
    return {"history": history}


def _reach(samples: PatchSamples) -> float:
    """Distance of frames two apart the reversal test trusts: the 90th percentile of the tracked
    ``|z|`` of the separation-2 samples (beyond, the speckle has mostly decorrelated)."""
    t = samples.target[(samples.sep == 2)[:, None] & samples.mask]
    return float(np.percentile(t, 90)) if t.size else 1.5


#: At most this many training sweeps measure the sign, prior and uncertainty after training
#: (spread over the list: every dataset given contributes).
STAT_SWEEPS = 12


def _statistics(est, sweeps, *, measured=None, progress=None):
    """Fit ``est``'s sign, prior and uncertainty on (at most :data:`STAT_SWEEPS` of) ``sweeps``
    (``measured``: their :meth:`measure` results with ``est`` as it is, when at hand)."""
    from ..estimators.classical import training_params

    if measured is None and len(sweeps) > STAT_SWEEPS:
        sweeps = [sweeps[int(k)] for k in np.linspace(0, len(sweeps) - 1, STAT_SWEEPS).round()]
    if measured is None:
        measured = _each(sweeps, lambda k, s: est.measure(s.with_(poses=None)), progress, "measure")
    est.fit_statistics([training_params(s) for s in sweeps], measured)


def _each(sweeps, fn, progress, label: str) -> list:
    """``[fn(k, sweep) for each sweep]``, reported to ``progress`` as stage ``label``."""
    out = []
    if progress is not None:
        progress.stage(label, total=len(sweeps))
    for k, s in enumerate(sweeps):
        out.append(fn(k, s))
        if progress is not None:
            progress.update(k + 1, len(sweeps))
    return out


def _samples(sweeps, est, *, max_starts=None, progress=None, label="patches") -> PatchSamples:
    return PatchSamples.concat(_each(sweeps, lambda k, s: patch_samples(s, est, index=k, max_starts=max_starts),
                                     progress, label))


def train_speckle(train_sweeps, val_sweeps, *, epochs: int = 8, seed: int = 0, lr: float = 2e-3, width: int = 32,
                  context: bool = True, max_starts: int | None = None, batch: int = 64, progress=None, log=None,
                  est=None):
    """A :class:`~dc2core.estimators.speckle_net.SpeckleNetEstimator` trained on tracked sweeps
    (lists of sweeps; ``val_sweeps`` may be empty). Returns (estimator, training summary)."""
    from ..estimators.speckle_net import SpeckleNetEstimator

    if not train_sweeps:
        raise DC2Error("training the speckle network needs at least one tracked sweep, got none")
    t0 = time.perf_counter()
    est = est or SpeckleNetEstimator(width=width, context=context)
    train = _samples(train_sweeps, est, max_starts=max_starts, progress=progress)
    val = _samples(val_sweeps, est, max_starts=max_starts, progress=progress, label="validation patches") \
        if val_sweeps else None
    summary = train_network(est, train, val, epochs=epochs, lr=lr, seed=seed, batch=batch, progress=progress, log=log)
    est.reach_mm = _reach(train)
    _statistics(est, train_sweeps, progress=progress)
    summary.update({"train_samples": len(train), "val_samples": 0 if val is None else len(val),
                    "seconds": round(time.perf_counter() - t0, 1), "epochs": epochs, "seed": seed, "lr": lr})
    return est, summary


def _depth_scale(est, sweeps, measured) -> list:
    """Per depth row, sum of tracked |z| over sum of the network's distance (neighbouring frames,
    patches the network sees: distance below :attr:`reach_mm`), on unscaled measurements."""
    num, den = np.zeros(est.n_depths), np.zeros(est.n_depths)
    for s, m in zip(sweeps, measured):
        g = m["grid"]
        po = np.asarray(s.poses, float)
        rel = np.linalg.inv(po[:-1]) @ po[1:]
        pts = np.concatenate([g.centre_mm, np.zeros((len(g.band), 1)), np.ones((len(g.band), 1))], 1)
        z = np.abs(np.einsum("tj,pj->tp", rel[:, 2, :], pts))
        ok = np.isfinite(m["d"]) & (m["d"] < est.reach_mm)
        for k in range(est.n_depths):
            sel = ok & (g.band == k)[None, :]
            num[k] += z[sel].sum()
            den[k] += m["d"][sel].sum()
    fill = num.sum() / den.sum() if den.sum() > 0 else 1.0
    return [float(n / d) if d > 0 else float(fill) for n, d in zip(num, den)]


def measure_unscaled(est, sweeps, *, progress=None, label: str = "measure") -> list:
    """:meth:`measure` of every sweep (poses withheld) by ``est`` without its depth scale: what
    :func:`calibrate_speckle` and :func:`speckle_drift_band` start from (``raw=``)."""
    kept, est.depth_scale = est.depth_scale, []
    try:
        return _each(sweeps, lambda k, s: est.measure(s.with_(poses=None)), progress, label)
    finally:
        est.depth_scale = kept


def calibrate_speckle(base, sweeps, *, epochs: int = 0, lr: float = 3e-4, seed: int = 0, scale: bool = True,
                      progress=None, raw: list | None = None):
    """``base`` (a loaded speckle-net estimator; changed in place and returned) adapted to the
    user's tracked ``sweeps``: fine-tuned for ``epochs`` (0: not at all), its per-depth distance
    scale measured on them (``scale``), and its sign, prior, reach and uncertainty refitted.
    ``raw``: :func:`measure_unscaled` of ``sweeps`` by ``base`` as given, to reuse (only with
    ``epochs=0``: a fine-tuned network measures anew)."""
    if raw is not None and epochs > 0:
        raise ValueError("raw measurements are those of the base network: they cannot be reused with epochs > 0")
    if raw is not None and len(raw) != len(sweeps):
        raise ValueError(f"raw has {len(raw)} measurements for {len(sweeps)} sweeps")
    summary = {"epochs": epochs, "lr": lr, "seed": seed}
    if epochs > 0:
        data = _samples(sweeps, base, progress=progress)
        summary.update(train_network(base, data, None, epochs=epochs, lr=lr, seed=seed, init=True, progress=progress))
        summary["samples"] = len(data)
    measured = None
    if scale:
        if raw is None:
            raw = measure_unscaled(base, sweeps, progress=progress)
        base.depth_scale = _depth_scale(base, sweeps, raw)
        summary["depth_scale"] = base.depth_scale
        measured = [_rescaled(base, m) for m in raw]  # the same measurements with the scale applied
    _statistics(base, sweeps, measured=measured, progress=progress)
    return base, summary


def _rescaled(est, meas: dict) -> dict:
    """A copy of unscaled measurements with ``est``'s depth scale applied."""
    m = dict(meas)
    m["d"], m["v"] = est._scaled(meas["d"], meas["v"], meas["grid"])
    m["dd"], m["vv"] = est._scaled(meas["dd"], meas["vv"], meas["grid"])
    return m


#: Folds of the drift band of a fine-tuned speckle-net: leave-one-out up to this many sweeps,
#: then this many folds (each fine-tuning costs about as much as the calibration itself).
BAND_FOLDS = 4


def band_folds(n: int) -> list[list[int]]:
    """The held-out sweeps of each fold of the drift band: leave-one-out for up to
    :data:`BAND_FOLDS` sweeps, else :data:`BAND_FOLDS` interleaved folds (sweep i in fold i mod K)."""
    k = min(n, BAND_FOLDS)
    return [list(range(f, n, k)) for f in range(k)]


def speckle_drift_band(base, sweeps, *, epochs: int = 0, lr: float = 3e-4, seed: int = 0, progress=None,
                       raw: list | None = None, groups=None):
    """The drift band of ``base`` calibrated on ``sweeps`` by :func:`calibrate_speckle` (with
    ``epochs``, ``lr``, ``seed``), measured by estimating each sweep with a calibration that did
    not see it, and calibrated on those estimates by :func:`dc2core.uncertainty.fit_drift_model`.
    None for fewer than 3 sweeps.

    - ``epochs == 0``: leave-one-out; each sweep estimated by ``base`` with the depth scale, sign,
      prior and uncertainty of the others. The network is not fine-tuned, so its distances are
      measured once per sweep (``raw``: :func:`measure_unscaled` of ``sweeps`` by ``base``, to
      reuse) and the band costs one pass over the sweeps.
    - ``epochs > 0``: each fold of :func:`band_folds` runs the whole calibration, fine-tuning
      included, on the other sweeps and estimates its held-out ones. A band fitted on folds whose
      network was not fine-tuned (as before 2026-12-24) described a worse estimator than the one
      it was shipped with: on the abdominal family, 4.0x the mean true drift against 2.6x, at 4
      sweeps (docs/results.md, "Cross-probe"). It costs about one calibration per fold.

    ``groups``: the sweep each of ``sweeps`` is a run of (:func:`dc2core.training.calibrate.calibration_runs`):
    the folds leave whole sweeps out.
    """
    from ..estimators.classical import training_params
    from ..uncertainty import fit_drift_model
    from .calibrate import _groups, _left_out

    groups = _groups(sweeps, groups)
    n_groups = len(set(groups))
    if n_groups < 3:
        return None
    n = len(sweeps)
    if epochs > 0:
        if raw is not None:
            raise ValueError("raw measurements are those of the base network: they cannot be reused with epochs > 0")
        ids = sorted(set(groups))
        folds = [[i for i in range(n) if groups[i] in {ids[g] for g in fold}] for fold in band_folds(n_groups)]
        cases = [None] * n
        if progress is not None:
            progress.stage("drift band (calibration per fold)", total=len(folds))
        for f, held in enumerate(folds):
            train = [sweeps[j] for j in range(n) if j not in held]
            est, _ = calibrate_speckle(base.copy(), train, epochs=epochs, lr=lr, seed=seed)
            for i in held:
                pred = est.predict(sweeps[i].with_(poses=None)).params
                cases[i] = (training_params(sweeps[i]), pred, sweeps[i].shape, sweeps[i].spacing)
            if progress is not None:
                progress.update(f + 1, len(folds))
        how = ("leave-one-out" if len(folds) == n_groups else f"{len(folds)} folds") + \
            f" over {_left_out(n, groups)} of dc2 calibrate (speckle-net, each fold calibrated with {epochs} " \
            "epochs of fine-tuning)"
        return fit_drift_model(cases, calibrated_on=how)
    if raw is None:
        raw = measure_unscaled(base, sweeps, progress=progress, label="drift band")
    elif len(raw) != len(sweeps):
        raise ValueError(f"raw has {len(raw)} measurements for {len(sweeps)} sweeps")
    cases = []
    for i, s in enumerate(sweeps):
        fold = base.copy()
        others = [j for j in range(len(sweeps)) if groups[j] != groups[i]]
        fold.depth_scale = _depth_scale(fold, [sweeps[j] for j in others], [raw[j] for j in others])
        fold.fit_statistics([training_params(sweeps[j]) for j in others], [_rescaled(fold, raw[j]) for j in others])
        pred = fold.predict(s.with_(poses=None), measured=_rescaled(fold, raw[i])).params
        cases.append((training_params(s), pred, s.shape, s.spacing))
    return fit_drift_model(cases, calibrated_on=f"leave-one-out over {_left_out(n, groups)} of dc2 calibrate "
                                                "(speckle-net, depth scale per fold, network not fine-tuned)")
