"""Many simulated cases on disk: files, ``manifest.csv``, patient-wise splits, resumable, parallel.

Layout of ``out_dir``::

    dataset.json                 the parameters (a rerun must match them, or pass overwrite)
    manifest.csv                 case, patient, split, path, mask_path, frames, prostate_cc
    NAME.igs.mha                 frames + per-frame ImageToReferenceTransform (PLUS)
    NAME_mask.igs.mha            prostate masks, same geometry
    NAME.json                    patient id, prostate volume, seeds, probe and sweep parameters

A case counts as done when its ``NAME.json`` exists (written last, atomically, after both
images): a rerun keeps done cases and redoes the rest.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DC2Error, OutputExistsError
from ..io.manifest import write_manifest

SPLITS = (("train", 0.70), ("val", 0.15), ("test", 0.15))
MANIFEST_FIELDS = ("case", "patient", "split", "path", "mask_path", "frames", "prostate_cc")


@dataclass(frozen=True)
class CaseSpec:
    name: str
    patient: str
    split: str
    seed: int
    patient_seed: int
    n_frames: int
    height: int
    width: int
    probe_overrides: tuple
    probe_family: str | None = None
    motion: str | None = None
    reversals: int | None = None
    appearance: str | None = None


def _derive(*key: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, dtype=np.uint32)[0])


def patient_splits(n_patients: int, seed: int) -> list[str]:
    """Deterministic split per patient index: 70/15/15 train/val/test (at least one each when P >= 3)."""
    order = np.random.default_rng([int(seed), 0x5B11]).permutation(n_patients)
    n_val = int(round(SPLITS[1][1] * n_patients))
    n_test = int(round(SPLITS[2][1] * n_patients))
    if n_patients >= 3:
        n_val, n_test = max(n_val, 1), max(n_test, 1)
    out = ["train"] * n_patients
    for rank, p in enumerate(order):
        if rank < n_test:
            out[p] = "test"
        elif rank < n_test + n_val:
            out[p] = "val"
    return out


def plan_dataset(patients: int, sweeps_per_patient: int, seed: int, *, frames=(60, 300), height=480, width=640,
                 probe_overrides: dict | None = None, probe_family: str | None = None, motion: str | None = None,
                 reversals: int | None = None, appearance: str | None = None,
                 appearance_mix: tuple | None = None) -> list[CaseSpec]:
    """The cases of a dataset, deterministic for ``seed`` (the family and sweep kind change the
    probe and the motion, the appearance the look, never the seeds). ``appearance_mix``: family
    names, one drawn per case (:func:`~.appearance.family_for_case`)."""
    from .appearance import family_for_case

    lo, hi = (frames, frames) if isinstance(frames, (int, np.integer)) else tuple(frames)
    splits = patient_splits(patients, seed)
    rng = np.random.default_rng([int(seed), 0xF4A3])
    over = tuple(sorted((probe_overrides or {}).items()))
    out = []
    for p in range(patients):
        pseed = _derive(seed, p, 1)
        for k in range(sweeps_per_patient):
            cseed = _derive(seed, p, k, 2)
            look = family_for_case(tuple(appearance_mix), cseed) if appearance_mix else appearance
            out.append(CaseSpec(name=f"p{p:04d}_s{k:02d}", patient=f"P{p:04d}", split=splits[p], seed=cseed,
                                patient_seed=pseed, n_frames=int(rng.integers(lo, hi + 1)), height=height, width=width,
                                probe_overrides=over, probe_family=probe_family, motion=motion, reversals=reversals,
                                appearance=look))
    return out


def _case_done(out: Path, name: str) -> dict | None:
    side = out / f"{name}.json"
    if not (side.exists() and (out / f"{name}.igs.mha").exists() and (out / f"{name}_mask.igs.mha").exists()):
        return None
    try:
        return json.loads(side.read_text())
    except (OSError, ValueError):
        return None


def write_case(sweep, out: Path, name: str, *, overwrite: bool = True, transforms=None) -> dict:
    """Write ``NAME.igs.mha``, ``NAME_mask.igs.mha`` and (last) ``NAME.json``; return the sidecar.
    ``transforms``: further per-frame transforms of the recording (:func:`~dc2core.io.write_plus_metafile`)."""
    from ..io import write_plus_metafile
    from ..io.outputs import atomic_file

    path = out / f"{name}.igs.mha"
    write_plus_metafile(sweep, path, overwrite=overwrite, write_masks=True, transforms=transforms)
    side = {k: v for k, v in sweep.meta.items() if k not in ("envelope", "beam")}
    side.update(case=name, frames=sweep.n_frames, spacing_mm=list(sweep.spacing), height=sweep.shape[0],
                width=sweep.shape[1], path=path.name, mask_path=f"{name}_mask.igs.mha")
    with atomic_file(out / f"{name}.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(side, indent=1))
    return side


def _run_case(args):
    spec, out = args
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from ..runtime import setup_torch
    from .case import probe_for_family, probe_for_seed, simulate_sweep

    threads = int(os.environ.get("DC2_SIM_THREADS", "1"))
    setup_torch(threads)
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))  # the render kernels too
    probe = None
    if spec.probe_family:
        probe = probe_for_family(spec.probe_family, spec.seed, height=spec.height, width=spec.width)
        probe = probe.with_overrides(dict(spec.probe_overrides))
    elif spec.probe_overrides:
        probe = probe_for_seed(spec.seed, height=spec.height, width=spec.width).with_overrides(dict(spec.probe_overrides))
    sweep = simulate_sweep(spec.seed, n_frames=spec.n_frames, probe=probe, height=spec.height, width=spec.width,
                           patient_seed=spec.patient_seed, name=spec.name, motion=spec.motion, reversals=spec.reversals,
                           appearance=spec.appearance)
    if spec.probe_family:
        sweep.meta["probe_family"] = spec.probe_family
    sweep.meta["patient_id"] = spec.patient
    sweep.meta["split"] = spec.split
    return write_case(sweep, Path(out), spec.name)


def _numeric_overrides(overrides) -> dict:
    """``{setting: value}`` validated, as numbers and sorted ("10" and 10.0 are the same dataset)."""
    if not overrides:
        return {}
    from .probe import ProbeConfig

    probe = ProbeConfig().with_overrides(overrides)
    return {k.strip().replace("-", "_"): getattr(probe, k.strip().replace("-", "_")) for k in sorted(overrides)}


def _opt_in(probe_family, motion, reversals, appearance=None, appearance_mix=None) -> dict:
    """The opt-in parameters that are set, validated (absent from dataset.json when unset, so
    a dataset made before they existed still matches its own parameters)."""
    from .appearance import appearance_family
    from .motion import MOTION_KINDS
    from .probe import probe_family as family_of

    out = {}
    if probe_family is not None:
        out["probe_family"] = family_of(probe_family).name
    if motion is not None:
        if motion not in MOTION_KINDS:
            raise DC2Error(f"unknown sweep kind {motion!r}; known: {', '.join(MOTION_KINDS)}")
        out["motion"] = motion
    if reversals is not None:
        if isinstance(reversals, bool) or not isinstance(reversals, (int, np.integer)) or not 0 <= reversals <= 5:
            raise DC2Error(f"reversals must be a whole number in [0, 5], got {reversals!r}")
        out["reversals"] = int(reversals)
    if appearance is not None and appearance_mix is not None:
        raise DC2Error("give an appearance family or an appearance mix, not both")
    if appearance is not None:
        out["appearance"] = appearance_family(appearance).name
    if appearance_mix is not None:
        mix = [appearance_family(n).name for n in appearance_mix]
        if not mix:
            raise DC2Error("an appearance mix needs at least one family")
        out["appearance_mix"] = mix
    return out


def simulate_dataset(out_dir, patients: int, sweeps_per_patient: int, seed: int, workers: int = 1, *,
                     frames=(60, 300), height: int = 480, width: int = 640, probe_overrides: dict | None = None,
                     probe_family: str | None = None, motion: str | None = None, reversals: int | None = None,
                     appearance: str | None = None, appearance_mix=None, overwrite: bool = False,
                     progress=None) -> Path:
    """Simulate ``patients x sweeps_per_patient`` cases into ``out_dir``; return the manifest path.

    Args:
        out_dir: folder (created; a folder of another dataset is refused unless ``overwrite``).
        patients, sweeps_per_patient: P >= 1 synthetic patients, K >= 1 sweeps each.
        seed: dataset seed (same seed and parameters -> same files).
        workers: processes (each case runs single-threaded in its worker).
        frames: frames per case, an int or an inclusive (min, max) range.
        height, width: frame size in pixels.
        probe_overrides: ``{setting: value}`` fixed for every case (others drawn per case).
        probe_family: a :data:`~.probe.PROBE_FAMILIES` name: every case uses that probe (its
            per-exam settings drawn per case), ``probe_overrides`` on top (opt-in).
        motion, reversals: sweep kind and long reversals of every case (opt-in; see
            :func:`~.case.simulate_sweep`).
        appearance: an :data:`~.appearance.APPEARANCE_FAMILIES` name for every case (opt-in).
        appearance_mix: family names; each case draws one (opt-in). With either, the manifest
            gains an ``appearance`` column (the case's family).
        overwrite: discard what ``out_dir`` holds and start again.
        progress: a :class:`dc2core.progress.Progress` (optional).
    """
    for name, v, lo in (("patients", patients, 1), ("sweeps_per_patient", sweeps_per_patient, 1), ("workers", workers, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise DC2Error(f"{name} must be a whole number >= {lo}, got {v!r}")
    f_lo, f_hi = (frames, frames) if isinstance(frames, (int, np.integer)) else tuple(frames)
    if not 1 <= f_lo <= f_hi <= 2000:
        raise DC2Error(f"frames must be in [1, 2000] (min <= max), got {frames!r}")
    probe_overrides = _numeric_overrides(probe_overrides)  # validated before anything is written
    opt_in = _opt_in(probe_family, motion, reversals, appearance, appearance_mix)
    out = Path(out_dir)
    params = {"patients": patients, "sweeps_per_patient": sweeps_per_patient, "seed": int(seed), "frames": [f_lo, f_hi],
              "height": height, "width": width, "probe_overrides": probe_overrides, **opt_in}
    desc = out / "dataset.json"
    if out.exists() and any(out.iterdir()):
        old = None
        try:
            old = json.loads(desc.read_text())
            old["probe_overrides"] = _numeric_overrides(old.get("probe_overrides"))
        except (OSError, ValueError, TypeError, AttributeError, DC2Error):
            old = None
        if old != params and not overwrite:
            raise OutputExistsError("exists and holds something else than this dataset (different parameters "
                                    "or not a dataset); pass --overwrite to replace it", path=out)
        if overwrite:
            import shutil

            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    from ..io.outputs import atomic_file

    with atomic_file(desc, overwrite=True) as tmp:
        tmp.write_text(json.dumps(params, indent=1))
    specs = plan_dataset(patients, sweeps_per_patient, seed, frames=(f_lo, f_hi), height=height, width=width,
                         probe_overrides=probe_overrides, probe_family=probe_family, motion=motion, reversals=reversals,
                         appearance=appearance, appearance_mix=opt_in.get("appearance_mix"))
    done = {s.name: _case_done(out, s.name) for s in specs}
    todo = [s for s in specs if done[s.name] is None]
    if progress is not None:
        progress.stage("simulate", len(specs))
        progress.update(len(specs) - len(todo), len(specs))
    n_done = len(specs) - len(todo)
    if todo:
        if workers == 1:
            results = map(_run_case, [(s, str(out)) for s in todo])
            pool = None
        else:
            import multiprocessing as mp

            pool = mp.get_context("spawn").Pool(min(workers, len(todo)))
            results = pool.imap_unordered(_run_case, [(s, str(out)) for s in todo])
        try:
            for side in results:
                done[side["case"]] = side
                n_done += 1
                if progress is not None:
                    progress.update(n_done, len(specs))
        finally:
            if pool is not None:
                pool.close()
                pool.join()
    if progress is not None:
        progress.close()
    manifest = out / "manifest.csv"
    looks = "appearance" in opt_in or "appearance_mix" in opt_in
    write_manifest(manifest, MANIFEST_FIELDS + (("appearance",) if looks else ()), (
        {"case": s.name, "patient": s.patient, "split": s.split, "path": done[s.name]["path"],
         "mask_path": done[s.name]["mask_path"], "frames": done[s.name]["frames"],
         "prostate_cc": done[s.name]["prostate_cc"], **({"appearance": s.appearance} if looks else {})}
        for s in specs))
    return manifest
