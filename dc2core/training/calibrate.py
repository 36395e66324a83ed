"""Calibration to the user's probe from a few tracked sweeps (``dc2 calibrate``).

- :func:`check_calibration_sweeps`: the sweeps are tracked, long enough, and of one frame size
  and pixel spacing (else a :class:`~dc2core.errors.SweepError` naming the file).
- :func:`calibration_runs`: the sweeps cut where their reader left frames out (INVALID statuses),
  so that nothing is fitted across them; the drift bands leave a whole sweep out at a time.
- :func:`calibration_provenance`: what a calibrated model records about its sweeps (files,
  frames, frame size, pixel spacing, probe settings where the files say them).
- :func:`calibrate_hybrid`: fit the :class:`~dc2core.estimators.hybrid.HybridEstimator`.
- :func:`finetune_network`: fine-tune a motion network (``dc2 train --init``'s path) on the sweeps.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from ..errors import DC2Error, SweepError

__all__ = ["MIN_FRAMES", "MAX_SWEEPS", "check_calibration_sweeps", "calibration_runs", "calibration_provenance",
           "calibrate_hybrid", "finetune_network"]

#: Fewest frames a calibration sweep must have (a few gaps say nothing about a probe's speckle).
MIN_FRAMES = 10
#: Most calibration sweeps accepted (the calibration is meant for a handful; train a model for more).
MAX_SWEEPS = 10
_SPACING_RTOL = 1e-4


def _source(sweep, fallback) -> str:
    return str(sweep.meta.get("source") or fallback)


def check_calibration_sweeps(sweeps, paths) -> None:
    """Refuse what cannot calibrate one probe: untracked, shorter than :data:`MIN_FRAMES`, or a
    frame size or pixel spacing different from the first sweep's."""
    if not sweeps:
        raise DC2Error("calibration needs at least one tracked sweep, got none")
    if len(sweeps) > MAX_SWEEPS:
        raise DC2Error(f"calibration takes 1 to {MAX_SWEEPS} tracked sweeps, got {len(sweeps)}; for more, train a "
                       "model (dc2 train)")
    first, first_path = sweeps[0], _source(sweeps[0], paths[0])
    for s, p in zip(sweeps, paths):
        src = _source(s, p)
        if s.poses is None:
            raise SweepError("has no tracking: calibration needs tracked sweeps (a pose per frame)", path=src)
        if s.n_frames < MIN_FRAMES:
            raise SweepError(f"has {s.n_frames} frames; a calibration sweep needs at least {MIN_FRAMES}", path=src)
        if s.shape != first.shape:
            raise SweepError(f"frames are {s.shape[0]} x {s.shape[1]} pixels, but {first_path} has "
                             f"{first.shape[0]} x {first.shape[1]}: calibrate one probe setting at a time", path=src)
        if not np.allclose(s.spacing, first.spacing, rtol=_SPACING_RTOL, atol=0):
            raise SweepError(f"pixel spacing is {tuple(round(float(v), 6) for v in s.spacing)} mm, but {first_path} "
                             f"has {tuple(round(float(v), 6) for v in first.spacing)} mm: calibrate one probe "
                             "setting at a time", path=src)


def calibration_runs(sweeps, paths, *, progress=None):
    """The checked calibration sweeps cut where their reader left frames out
    (:func:`dc2core.training.data.split_at_dropouts`; runs shorter than :data:`MIN_FRAMES` are
    skipped): (runs, the path of each, the index of each one's sweep, dropout summary or None).

    Raises:
        SweepError: a sweep with no run of :data:`MIN_FRAMES` consecutive frames.
    """
    from .data import dropout_message, split_sweeps_at_dropouts

    runs, group, cut = split_sweeps_at_dropouts(sweeps, MIN_FRAMES, progress=progress)
    for k, s in enumerate(sweeps):
        if k not in group:
            info = next(i for i in cut["per_sweep"] if i["case"] == s.name)
            raise SweepError(f"has no run of {MIN_FRAMES} consecutive frames to calibrate on ({dropout_message(info)})",
                             path=_source(s, paths[k]))
    return runs, [paths[g] for g in group], group, cut


def _probe_settings(sweep, path) -> dict | None:
    """The probe settings the sweep's files state: ``meta["probe"]``, else a simulator-style
    sidecar ``NAME.json`` beside the file holding ``"probe"``; None when nothing says."""
    if isinstance(sweep.meta.get("probe"), dict):
        return {"settings": sweep.meta["probe"], "family": sweep.meta.get("probe_family")}
    p = Path(path)
    name = p.name[: -len(".igs.mha")] if p.name.lower().endswith(".igs.mha") else p.stem
    side = p.with_name(name + ".json")
    try:
        d = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    if isinstance(d, dict) and isinstance(d.get("probe"), dict):
        return {"settings": d["probe"], "family": d.get("probe_family"), "from": str(side)}
    return None


def _common_probe(probes: list) -> dict | None:
    """The settings every sweep's files agree on, those that vary, and each sweep's (None: no file says)."""
    known = [p for p in probes if p]
    if not known:
        return None
    keys = set.intersection(*(set(p["settings"]) for p in known))
    first = known[0]["settings"]
    common = {k: first[k] for k in sorted(keys) if all(p["settings"][k] == first[k] for p in known)}
    families = {p.get("family") for p in known}
    return {"family": families.pop() if len(families) == 1 else None, "settings": common,
            "varies": sorted(keys - set(common)), "known_for": f"{len(known)} of {len(probes)} sweeps",
            "per_sweep": probes}


def sweep_tilt_lever(sweep):
    """The tracked tilt lever of one calibration sweep (:func:`dc2core.metrics.tilt_lever_mm`), None
    without tilt."""
    from ..geometry import poses_to_params
    from ..metrics import tilt_lever_mm

    v = tilt_lever_mm(poses_to_params(sweep.require_poses(why="calibration")))
    return round(v, 2) if np.isfinite(v) else None


def calibration_provenance(sweeps, paths, *, base=None, seconds: float | None = None, dropouts=None) -> dict:
    """What a calibrated model records: sweeps, frame size, pixel spacing, probe settings, and each
    sweep's tracked tilt lever (``tilt_lever_mm``: the out-of-plane estimate splits tZ and αX as these
    sweeps do, docs/evaluation.md). ``dropouts``: :func:`calibration_runs`' summary, when sweeps were
    cut (``sweeps`` are then the runs)."""
    from .. import __version__
    from ..checkpoint import machine_description

    probes = [_probe_settings(s, p) for s, p in zip(sweeps, paths)]
    return {
        "calibrated_by": "dc2 calibrate",
        "dc2_version": __version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_description(),
        "base": None if base is None else str(base),
        "sweeps": [{"path": str(Path(p).resolve()), "name": s.name, "frames": s.n_frames} for s, p in zip(sweeps, paths)],
        "n_sweeps": len(sweeps),
        "n_gaps": int(sum(s.n_frames - 1 for s in sweeps)),
        "frame_size": [int(sweeps[0].shape[0]), int(sweeps[0].shape[1])],
        "pixel_spacing_mm": [float(v) for v in sweeps[0].spacing],
        "probe": _common_probe(probes),
        "tilt_lever_mm": [sweep_tilt_lever(s) for s in sweeps],
        **({"seconds": round(seconds, 1)} if seconds is not None else {}),
        **({"dropouts": dropouts} if dropouts else {}),
    }


def calibrate_hybrid(sweeps, *, base=None, progress=None, measured=None):
    """A :class:`~dc2core.estimators.hybrid.HybridEstimator` fitted on ``sweeps`` (settings from
    the ``base`` hybrid estimator when given; ``measured``: :func:`measure_sweeps` of them, reused)."""
    est = _hybrid_like(base)

    def each():
        if progress is not None:
            progress.stage("calibrate", total=len(sweeps))
        for k, s in enumerate(sweeps):
            yield s
            if progress is not None:
                progress.update(k + 1, len(sweeps))

    return est.fit(each(), measured=measured)


def measure_sweeps(sweeps, base=None, *, progress=None) -> list:
    """Each sweep's registration and patch correlations (:meth:`HybridEstimator.measure`), once."""
    est = _hybrid_like(base)
    if progress is not None:
        progress.stage("measure", total=len(sweeps))
    out = []
    for k, s in enumerate(sweeps):
        out.append(est.measure(s.with_(poses=None)))
        if progress is not None:
            progress.update(k + 1, len(sweeps))
    return out


def _groups(sweeps, groups) -> list:
    return list(range(len(sweeps))) if groups is None else list(groups)


def _left_out(n_runs: int, groups) -> str:
    n = len(set(groups))
    return f"the {n} sweeps" if n == n_runs else f"the {n} sweeps ({n_runs} runs between frames left out)"


def hybrid_drift_band(sweeps, base=None, *, measured, progress=None, groups=None):
    """The drift band of a hybrid calibrated on ``sweeps``, measured leave-one-out: each sweep is
    estimated by a hybrid calibrated on the others (``measured``: :func:`measure_sweeps` of the
    sweeps, reused), and :func:`dc2core.uncertainty.fit_drift_model` calibrates the band on those
    estimates. None for fewer than 3 sweeps (no spread to measure). ``groups``: the sweep each of
    ``sweeps`` is a run of (:func:`calibration_runs`): a whole sweep is left out at a time."""
    from ..estimators.classical import training_params
    from ..uncertainty import fit_drift_model

    groups = _groups(sweeps, groups)
    if len(set(groups)) < 3:
        return None
    meas = list(measured)
    if progress is not None:
        progress.stage("drift band", total=len(sweeps))
    cases = []
    for i, s in enumerate(sweeps):
        others = [j for j in range(len(sweeps)) if groups[j] != groups[i]]
        h = _hybrid_like(base).fit([sweeps[j] for j in others], measured=[meas[j] for j in others])
        pred = h.predict(s.with_(poses=None), measured=meas[i]).params
        cases.append((training_params(s), pred, s.shape, s.spacing))
        if progress is not None:
            progress.update(i + 1, len(sweeps))
    return fit_drift_model(cases, calibrated_on=f"leave-one-out over {_left_out(len(sweeps), groups)} of dc2 calibrate")


def _hybrid_like(base=None):
    from ..estimators.hybrid import HybridEstimator

    return HybridEstimator() if base is None else HybridEstimator(
        registration=base.registration, n_depths=base.n_depths, n_lateral=base.n_lateral, patch_mm=base.patch_mm,
        smooth_gaps=base.smooth_gaps, debias=base.debias, noise_floor=base.noise_floor)


def finetune_network(base, sweeps, out, *, epochs: int = 4, seed: int = 0, lr: float | None = None, device="cpu",
                     provenance: dict | None = None, progress=None) -> Path:
    """Fine-tune the motion network ``base`` (.safetensors) on the tracked ``sweeps`` and write
    ``out`` (.safetensors) with the calibration in its provenance.

    As ``dc2 train --init``: the base's architecture, N, S, preprocessing and label scale, the
    training settings of its preset (``epochs``, ``seed``, ``lr`` replaced); every sweep trains
    (no validation split: with a handful of sweeps each one counts), and the model after the
    last epoch is kept.
    """
    from ..checkpoint import read_model_file
    from ..config import Config, preset
    from .data import prepare_case
    from .trainer import Trainer

    meta, _ = read_model_file(base)
    init_cfg = Config.from_dict(meta["config"])
    train = {"epochs": int(epochs), "seed": int(seed), **({"lr": float(lr)} if lr is not None else {})}
    cfg = preset(init_cfg.preset if init_cfg.preset in ("paper", "small") else "small")
    cfg = Config(preset=cfg.preset, model=init_cfg.model, train=cfg.train, preprocess=init_cfg.preprocess)
    cfg = cfg.override(train=train)
    n = cfg.model.n_frames
    cases = []
    for k, s in enumerate(sweeps):
        if s.n_frames < n + 1:
            raise SweepError(f"has {s.n_frames} frames; fine-tuning this N={n} network needs at least {n + 1}",
                             path=s.meta.get("source"))
        cases.append(prepare_case(s, cfg, case=f"{k:02d}_{s.name}", split="train"))
    out = Path(out)
    run = out.absolute().parent / f".{out.name}.run"
    if run.exists():
        shutil.rmtree(run)
    try:
        trainer = Trainer(cfg, cases, [], run, device=device, init=base, progress=progress,
                          data_description="dc2 calibrate: " + ", ".join(str(s.meta.get("source", s.name)) for s in sweeps),
                          extra_provenance={"calibration": provenance or {}})
        trainer.fit()
        tmp = out.absolute().parent / f".{out.name}.partial.safetensors"
        shutil.copyfile(run / "last.safetensors", tmp)
        tmp.replace(out)
    finally:
        shutil.rmtree(run, ignore_errors=True)
    return out
