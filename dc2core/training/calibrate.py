"""Calibration to the user's probe from a few tracked sweeps (``dc2 calibrate``).

- :func:`check_calibration_sweeps`: the sweeps are tracked, long enough, and of one frame size
  and pixel spacing (else a :class:`~dc2core.errors.SweepError` naming the file); the checks are
  those of :class:`CalibrationSweeps`, which ``dc2 evaluate --method hybrid`` applies to its
  training split.
- :func:`calibration_runs`: the sweeps cut where their reader left frames out (INVALID statuses),
  so that nothing is fitted across them; the drift bands leave a whole sweep out at a time.
- :func:`calibration_provenance`: what a calibrated model records about its sweeps (files,
  frames, frame size, pixel spacing, probe settings where the files say them, the base model's
  path, SHA-256 and provenance).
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

__all__ = ["MIN_FRAMES", "MAX_SWEEPS", "CalibrationSweeps", "check_calibration_sweeps", "calibration_runs",
           "calibration_provenance",
           "calibrate_hybrid", "finetune_network"]

#: Fewest frames a calibration sweep must have (a few gaps say nothing about a probe's speckle).
MIN_FRAMES = 10
#: Most calibration sweeps accepted (the calibration is meant for a handful; train a model for more).
MAX_SWEEPS = 10
_SPACING_RTOL = 1e-4


def _source(sweep, fallback) -> str:
    return str(sweep.meta.get("source") or fallback)


#: What a mixed set of sweeps is told to do (dc2 calibrate's words; dc2 evaluate --method hybrid gives its own).
ONE_SETTING_ADVICE = "calibrate one probe setting at a time"


class CalibrationSweeps:
    """The sweeps of one calibration (or one fit of the hybrid by ``dc2 evaluate --method hybrid``),
    checked one at a time as they come (:meth:`add`: a :class:`~dc2core.errors.SweepError` naming
    the file for an untracked sweep, one shorter than :data:`MIN_FRAMES`, or, with ``one_setting``,
    one whose frame size or pixel spacing differs from the first sweep's), and what a calibrated
    model records about them (:meth:`provenance`). Only small per-sweep records are kept, so a
    fit that reads one sweep at a time stays so.

    Args:
        one_setting: refuse a frame size or pixel spacing other than the first sweep's (what
            ``dc2 calibrate`` always does); False records their ranges instead.
        advice: the end of the refusal of a mixed set (what to do instead).
    """

    def __init__(self, *, one_setting: bool = True, advice: str = ONE_SETTING_ADVICE):
        self.one_setting, self.advice = one_setting, advice
        self.records: list[dict] = []
        self._first = None  # (path, shape, spacing) of the first sweep

    def __len__(self) -> int:
        return len(self.records)

    def add(self, sweep, path) -> None:
        src = _source(sweep, path)
        if sweep.poses is None:
            raise SweepError("has no tracking: calibration needs tracked sweeps (a pose per frame)", path=src)
        if sweep.n_frames < MIN_FRAMES:
            raise SweepError(f"has {sweep.n_frames} frames; a calibration sweep needs at least {MIN_FRAMES}", path=src)
        if self._first is None:
            self._first = (src, tuple(sweep.shape), np.asarray(sweep.spacing, float))
        first_path, shape, spacing = self._first
        if self.one_setting and tuple(sweep.shape) != shape:
            raise SweepError(f"frames are {sweep.shape[0]} x {sweep.shape[1]} pixels, but {first_path} has "
                             f"{shape[0]} x {shape[1]}: {self.advice}", path=src)
        if self.one_setting and not np.allclose(sweep.spacing, spacing, rtol=_SPACING_RTOL, atol=0):
            raise SweepError(f"pixel spacing is {tuple(round(float(v), 6) for v in sweep.spacing)} mm, but "
                             f"{first_path} has {tuple(round(float(v), 6) for v in spacing)} mm: {self.advice}",
                             path=src)
        self.records.append({"path": str(Path(path).resolve()), "name": sweep.name, "frames": sweep.n_frames,
                             "shape": [int(v) for v in sweep.shape], "spacing": [float(v) for v in sweep.spacing],
                             "probe": _probe_settings(sweep, path), "tilt_lever_mm": sweep_tilt_lever(sweep)})

    def provenance(self, *, base=None, seconds: float | None = None, calibrated_by: str = "dc2 calibrate") -> dict:
        """What the calibrated model records: its sweeps (resolved paths, names, frames), the frame
        size and pixel spacing (with ``one_setting`` off and several of them: ``null``, and their
        ``frame_sizes`` and ``pixel_spacing_mm_range``), the probe settings where the files state
        them, each sweep's tracked tilt lever (``tilt_lever_mm``: the out-of-plane estimate splits
        tZ and αX as these sweeps do, docs/evaluation.md), and the ``base`` model it started from
        (:func:`dc2core.provenance.model_file_record`: resolved path, SHA-256, its own provenance)."""
        from .. import __version__
        from ..checkpoint import machine_description
        from ..provenance import model_file_record

        recs = self.records
        if not recs:
            raise DC2Error("calibration needs at least one tracked sweep, got none")
        sizes = sorted({tuple(r["shape"]) for r in recs})
        spacings = np.array([r["spacing"] for r in recs])
        one_spacing = np.allclose(spacings, spacings[0], rtol=_SPACING_RTOL, atol=0)
        out = {
            "calibrated_by": calibrated_by,
            "dc2_version": __version__,
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": machine_description(),
            "base": None if base is None else model_file_record(base),
            "sweeps": [{k: r[k] for k in ("path", "name", "frames")} for r in recs],
            "n_sweeps": len(recs),
            "n_gaps": int(sum(r["frames"] - 1 for r in recs)),
            "frame_size": list(sizes[0]) if len(sizes) == 1 else None,
            "pixel_spacing_mm": [float(v) for v in spacings[0]] if one_spacing else None,
            "probe": _common_probe([r["probe"] for r in recs]),
            "tilt_lever_mm": [r["tilt_lever_mm"] for r in recs],
            **({"seconds": round(seconds, 1)} if seconds is not None else {}),
        }
        if len(sizes) > 1:
            out["frame_sizes"] = [list(s) for s in sizes]
        if not one_spacing:
            out["pixel_spacing_mm_range"] = [float(spacings.min()), float(spacings.max())]
        return out


def check_calibration_sweeps(sweeps, paths) -> CalibrationSweeps:
    """Refuse what cannot calibrate one probe: no sweep or more than :data:`MAX_SWEEPS`, and
    (:meth:`CalibrationSweeps.add`) untracked, shorter than :data:`MIN_FRAMES`, or a frame size or
    pixel spacing different from the first sweep's. Returns the checked :class:`CalibrationSweeps`."""
    if not sweeps:
        raise DC2Error("calibration needs at least one tracked sweep, got none")
    if len(sweeps) > MAX_SWEEPS:
        raise DC2Error(f"calibration takes 1 to {MAX_SWEEPS} tracked sweeps, got {len(sweeps)}; for more, train a "
                       "model (dc2 train)")
    checked = CalibrationSweeps()
    for s, p in zip(sweeps, paths):
        checked.add(s, p)
    return checked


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
    """What a model calibrated by ``dc2 calibrate`` on ``sweeps`` records
    (:meth:`CalibrationSweeps.provenance`; the sweeps checked as :func:`check_calibration_sweeps` does).
    ``dropouts``: :func:`calibration_runs`' summary, when sweeps were cut."""
    prov = check_calibration_sweeps(sweeps, paths).provenance(base=base, seconds=seconds)
    return {**prov, **({"dropouts": dropouts} if dropouts else {})}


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
                     provenance: dict | None = None, progress=None, freeze_bn: bool = False) -> Path:
    """Fine-tune the motion network ``base`` (.safetensors) on the tracked ``sweeps`` and write
    ``out`` (.safetensors) with the calibration in its provenance.

    As ``dc2 train --init``: the base's architecture, N, S, preprocessing and label scale, the
    training settings of its preset (``epochs``, ``seed``, ``lr`` replaced); every sweep trains
    (no validation split: with a handful of sweeps each one counts), and the model after the
    last epoch is kept. ``freeze_bn``: keep the base's BatchNorm statistics (measured: better for a
    probe the base knows, worse for a new one; docs/training.md).
    """
    from ..checkpoint import read_model_file
    from ..config import Config, preset
    from .data import prepare_case
    from .trainer import Trainer

    meta, _ = read_model_file(base)
    init_cfg = Config.from_dict(meta["config"])
    # freeze_bn: the base's BatchNorm statistics are kept; else recomputed on these sweeps (docs/training.md)
    train = {"epochs": int(epochs), "seed": int(seed), "freeze_bn": bool(freeze_bn),
             **({"lr": float(lr)} if lr is not None else {})}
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
