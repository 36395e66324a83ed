"""Calibrate and check the drift band of a motion model (issue #16): `python -m benchmarks.uncertainty`.

1. ``dc2 simulate-dataset`` three sets of sweeps the model never saw: a *calibration* set and a
   *test* set with the bundled model's training geometry and unseen seeds, and a *one-probe* set
   (one probe model's hardware, like ``make benchmark``'s data: another distribution).
2. ``dc2 evaluate`` the model on the calibration set: its ``uncertainty.json`` is the drift band
   fitted there (dc2core/uncertainty.py).
3. With that band beside a copy of the model (``<stem>.uncertainty.json``), ``dc2 evaluate`` on the
   test and one-probe sets: per sweep the band's p90 and whether the true final drift (frame
   centre, first frames aligned) lies below it.
4. The report (markdown, ``--out``): coverage (target 85-95 %) and mean p90 / mean true drift
   (target <= 2); ``--install`` copies the band next to the bundled model.
5. ``--loo``: the band's forms compared by a leave-one-out over the calibration sweeps alone (each
   sweep's band fitted on the others; from step 2's motion files, no network run): how the
   default form (dc2core/uncertainty.py) was chosen without looking at the test sets.

Every step is a real ``dc2`` command (a subprocess); finished steps are kept (``--work``).
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "dc2core" / "weights" / "dc2net_small_registered.json"  # the default estimator
#: The bundled model's training geometry (dc2core/weights/README.md), other seeds.
GEOMETRY = ["--frames", "80", "140", "--height", "240", "--width", "320"]
SETS = {  # name -> (seed, extra simulate-dataset arguments)
    "calibration": (7001, []),
    "test": (7002, []),
    "one-probe": (7003, ["--one-probe"]),
    # --calibrate-on one-probe: the band calibrated on sweeps of the one-probe set's probe (other
    # patients), as a user calibrates it on their own tracked sweeps (`dc2 evaluate`)
    "one-probe-calibration": (7004, ["--one-probe"]),
    # benchmarks.known_angle_band: more sweeps of the generator for the band of a sweep whose angle is given
    "calibration-2": (7005, []),
}
#: --calibrate-on choice -> the set the band is fitted on
CALIBRATION_SETS = {"generator": "calibration", "one-probe": "one-probe-calibration"}


def dc2(work: Path, step: str, *args) -> None:
    """Run one `dc2` command; its wall time goes into WORK/times.json under ``step``."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "dc2core", *map(str, args)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"dc2 {args[0]} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    seconds = time.perf_counter() - t0
    times_file = work / "times.json"
    times = json.loads(times_file.read_text()) if times_file.exists() else {}
    times[step] = round(seconds, 1)
    times_file.write_text(json.dumps(times, indent=1))
    print(f"[uncertainty] {step}: {seconds:.0f} s", flush=True)


def geometry_args(frames=None, height=None, width=None) -> list[str]:
    """``simulate-dataset``'s frame count and size arguments: :data:`GEOMETRY` unless given."""
    g = dict(zip(("frames", "height", "width"), ([GEOMETRY[1], GEOMETRY[2]], GEOMETRY[4], GEOMETRY[6])))
    if frames:
        g["frames"] = [str(int(v)) for v in frames]
    if height:
        g["height"] = str(int(height))
    if width:
        g["width"] = str(int(width))
    return ["--frames", *g["frames"], "--height", g["height"], "--width", g["width"]]


def check_geometry(work: Path, geometry: list[str]) -> None:
    """A work folder holds the sets of one geometry: refuse to mix (its sets would be reused)."""
    f = work / "geometry.json"
    if f.exists():
        was = json.loads(f.read_text())
        if was != geometry:
            raise SystemExit(f"{work} holds sets simulated with {' '.join(was)}, not {' '.join(geometry)}: "
                             "use another --work")
    elif any((work / name / "manifest.csv").exists() for name in SETS) and geometry != GEOMETRY:
        raise SystemExit(f"{work} holds sets of the default geometry ({' '.join(GEOMETRY)}): use another --work")
    else:
        f.write_text(json.dumps(geometry))


def simulate(work: Path, name: str, patients: int, geometry: list[str] = GEOMETRY) -> Path:
    """The set's sweeps, and a manifest in which every case is in split "test"."""
    seed, extra = SETS[name]
    data = work / name
    if not (data / "manifest.csv").exists():
        dc2(work, f"simulate {name}", "simulate-dataset", "--out", data, "--patients", patients, "--sweeps-per-patient", 1, "--seed", seed,
            *geometry, "--workers", 2, *extra, "--progress-format", "none")
    every = work / f"{name}-eval"
    every.mkdir(exist_ok=True)
    with open(data / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["split"] = "test"  # every case: the manifest reader knows train, val and test
        r["path"] = str((data / r["path"]).resolve())
        r["mask_path"] = str((data / r["mask_path"]).resolve()) if r.get("mask_path") else ""
    with open(every / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return every


def model_work(work: Path, model: Path) -> Path:
    """The folder of one model's evaluations, band and banded copy: the simulated sets are shared by
    every model, an evaluation is not (a second ``--model`` on the same ``--work`` once reused the
    first model's evaluations, and installed its band)."""
    return work / "by-model" / Path(model).name


def evaluate(work: Path, model: Path, data: Path, name: str) -> dict:
    """``dc2 evaluate`` of ``model`` on ``data`` into ``work/eval-NAME`` (``work``: the model's
    :func:`model_work`), kept once done."""
    out = work / f"eval-{name}"
    if not (out / "summary.json").exists():
        dc2(work, f"evaluate {name}", "evaluate", "--model", model, "--data", data, "--split", "test", "--out", out, "--overwrite",
            "--no-plots", "--progress-format", "none")
    return json.loads((out / "summary.json").read_text())


def coverage_row(name: str, summary: dict) -> dict:
    cases = summary["cases"]
    drift = np.array([c["final_drift_centre_mm"] for c in cases])
    p90 = np.array([c["final_drift_mm_p90"] for c in cases])
    return {"set": name, "sweeps": len(cases), "coverage": float((drift <= p90).mean()),
            "mean_p90_mm": float(p90.mean()), "mean_drift_mm": float(drift.mean()),
            "ratio": float(p90.mean() / drift.mean()), "drift_rate": float(np.mean([c["drift_rate_percent"] for c in cases]))}


#: The forms the leave-one-out compares: label -> fit_drift_model arguments.
LOO_FORMS = {
    "additive bias, plain conformal scale (the form before)": dict(relative=False, tempering=0.0),
    "additive + relative (scale) bias, plain scale": dict(relative=True, tempering=0.0),
    "additive bias, tempered score 0.5": dict(relative=False, tempering=0.5),
    "additive + relative, tempered 0.25": dict(relative=True, tempering=0.25),
    "additive + relative, tempered 0.5 (the default)": dict(relative=True, tempering=0.5),
    "additive + relative, tempered 0.75": dict(relative=True, tempering=0.75),
    "one band for every sweep (tempering 1)": dict(relative=True, tempering=1.0),
}


def loo_rows(work: Path, mwork: Path, n_samples: int = 200, calibration: str = "calibration") -> tuple[list[dict], dict]:
    """Leave-one-out coverage and mean p90 / mean true drift of each of LOO_FORMS on the
    calibration sweeps (their true and estimated motion from the model's ``eval-calibration/motion``
    in ``mwork``, its :func:`model_work`), and the correlation of their true final drift with what
    might predict it."""
    from dc2core.io import read_sweep
    from dc2core.uncertainty import _final_centre_drift, fit_drift_model, propagate

    with open(work / f"{calibration}-eval" / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    cases = []
    for r in rows:
        a = np.loadtxt(mwork / f"eval-{calibration}" / "motion" / f"{r['case']}.csv", delimiter=",", skiprows=1)
        sweep = read_sweep(r["path"])
        cases.append((a[:, :6], a[:, 6:], sweep.shape, sweep.spacing))
    drift = np.array([_final_centre_drift(*c) for c in cases])
    what = {"gaps": [len(t) for t, _, _, _ in cases], "estimated tilt |sum ax|": [abs(e[:, 3].sum()) for _, e, _, _ in cases],
            "true tilt |sum ax|": [abs(t[:, 3].sum()) for t, _, _, _ in cases],
            "estimated elevational travel |sum tz|": [abs(e[:, 2].sum()) for _, e, _, _ in cases]}
    correlations = {k: float(np.corrcoef(drift, v)[0, 1]) for k, v in what.items()}
    resample = np.random.default_rng(0).integers(0, len(cases), size=(2000, len(cases)))  # sweeps, bootstrapped
    out, before = [], None
    for label, kw in LOO_FORMS.items():
        bands = []
        for i, (_, e, shape, sp) in enumerate(cases):
            band = fit_drift_model(cases[:i] + cases[i + 1:], n_samples=n_samples, **kw)
            bands.append(propagate(e, band, frame_shape=shape, spacing=sp, n_samples=n_samples).final_drift_mm_p90)
        bands = np.array(bands)
        before = bands if before is None else before
        diff = (bands[resample].mean(axis=1) - before[resample].mean(axis=1)) / drift[resample].mean(axis=1)
        out.append({"form": label, "coverage": float((drift <= bands).mean()), "ratio": float(bands.mean() / drift.mean()),
                    "diff_interval": tuple(float(x) for x in np.percentile(diff, [5, 95])),
                    "band_cv": float(bands.std() / bands.mean())})
        print(f"[uncertainty] leave-one-out {label}: {out[-1]}", flush=True)
    return out, correlations


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="benchmark-work/uncertainty", help="work folder (kept; steps resume)")
    ap.add_argument("--model", default=str(BUNDLED), help="motion model (default: the bundled one)")
    ap.add_argument("--patients", type=int, default=30, help="sweeps per set (one per patient)")
    ap.add_argument("--out", default=None, help="write the markdown report here")
    ap.add_argument("--install", action="store_true", help="copy the band beside the bundled model")
    ap.add_argument("--loo", action="store_true", help="add the leave-one-out comparison of the band's forms "
                    "on the calibration sweeps (about 10 min here)")
    ap.add_argument("--frames", type=int, nargs=2, metavar=("MIN", "MAX"), help="frames per sweep (default 80 140)")
    ap.add_argument("--height", type=int, help="frame height (default 240, the bundled DC2-Net's training size)")
    ap.add_argument("--width", type=int, help="frame width (default 320)")
    ap.add_argument("--calibrate-on", choices=sorted(CALIBRATION_SETS), default="generator",
                    help="fit the band on sweeps of the calibration generator (many probe models, the "
                         "bundled band's; default) or on other patients of the one-probe set's probe, as a "
                         "user calibrates the band on their own probe's tracked sweeps")
    args = ap.parse_args(argv)
    calset = CALIBRATION_SETS[args.calibrate_on]
    if args.install and calset != "calibration":
        ap.error("--install installs the generator's band only: a band fitted on one probe's sweeps is for that probe")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    geometry = geometry_args(args.frames, args.height, args.width)
    check_geometry(work, geometry)
    model = Path(args.model)
    data = {name: simulate(work, name, args.patients, geometry) for name in (calset, "test", "one-probe")}
    mwork = model_work(work, model)
    mwork.mkdir(parents=True, exist_ok=True)
    evaluate(mwork, model, data[calset], calset)
    band = mwork / f"eval-{calset}" / "uncertainty.json"
    stem = model.name.split(".")[0]
    # the banded copy and its evaluations: one folder per calibration set (their results differ)
    bwork = mwork if calset == "calibration" else mwork / f"band-{calset}"
    banded = bwork / "model"
    banded.mkdir(parents=True, exist_ok=True)
    if model.suffix.lower() == ".json":  # a registered estimator or a blend: the copy points to the same files
        spec = json.loads(model.read_text())
        if spec.get("base"):
            spec["base"] = str((model.parent / spec["base"]).resolve())
        for m in spec.get("members") or []:
            m["path"] = str((model.parent / m["path"]).resolve())
        (banded / model.name).write_text(json.dumps(spec, indent=2))
    else:
        shutil.copy2(model, banded / model.name)
    shutil.copy2(band, banded / f"{stem}.uncertainty.json")
    rows = [coverage_row(name, evaluate(bwork, banded / model.name, data[name], name)) for name in ("test", "one-probe")]
    fitted = json.loads(band.read_text())
    if args.install:  # beside the model, keeping its bands for other frame geometries (dc2core.uncertainty)
        from dc2core.uncertainty import DriftModel, load_drift_models, merge_bands, save_drift_models

        target = model.with_name(f"{stem}.uncertainty.json")
        fitted["calibrated_on"] = (f"{args.patients} sweeps simulated by `python -m benchmarks.uncertainty` "
                                   f"(simulate-dataset --seed {SETS['calibration'][0]} {' '.join(geometry)})")
        existing = load_drift_models(target) if target.is_file() else []
        bands = merge_bands(existing, DriftModel.from_dict(fitted, path=band))
        save_drift_models(bands, target)
        print(f"[uncertainty] installed {target} ({len(bands)} band{'s' if len(bands) > 1 else ''})")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    times = {}
    for f in (work / "times.json", mwork / "times.json", bwork / "times.json"):  # the shared simulations, then this model's evaluations
        times.update(json.loads(f.read_text()) if f.exists() else {})
    model_arg = "" if model.resolve() == BUNDLED else f" --model {args.model}"
    if geometry != GEOMETRY:
        model_arg += " " + " ".join(geometry)
    if calset != "calibration":
        model_arg += f" --calibrate-on {args.calibrate_on}"
    lines = [f"Written by `python -m benchmarks.uncertainty{model_arg} --patients {args.patients}"
             f"{' --install' if args.install else ''}{' --loo' if args.loo else ''}` on {stamp} (2-vCPU CPU VM). Step times (s, as measured "
             f"when each step ran; other jobs shared the machine): "
             + (", ".join(f"{k} {v:.0f}" for k, v in times.items()) or "not recorded") + ".", "",
             f"Model: `{model.name}`; band calibrated on {fitted['n_sweeps']} sweeps "
             f"(coverage there {100 * fitted['coverage_on_calibration']:.0f} %, conformal factor "
             f"{fitted['conformal_factor']:.2f}, tempering {fitted.get('tempering', 0):g}, reference p90 "
             f"{fitted.get('reference_p90_mm', 0):.2f} mm); additive bias std (tx ty tz mm, ax ay az deg per gap) "
             f"{' '.join(f'{v:.3f}' for v in fitted['bias_std'])}, relative (scale) bias std "
             f"{' '.join(f'{v:.3f}' for v in fitted.get('scale_std', [0] * 6))}, per-gap noise std "
             f"{' '.join(f'{v:.3f}' for v in fitted['noise_std'])}.", "",
             (f"Calibration sweeps: {args.patients} sweeps of the one-probe set's probe (seed "
              f"{SETS[calset][0]}), other patients than the one-probe test set's; the *test* set is then "
              "another distribution. " if calset != "calibration" else "")
             + "Targets (issue #16): the true final drift below the p90 in 85-95 % of sweeps, and mean p90 at most "
             "2x the mean true final drift. *test*: unseen seeds of the generator of the bundled band's calibration sweeps (the "
             + ("bundled model's training geometry" if geometry == GEOMETRY else "geometry " + " ".join(geometry))
             + ", many probe models); *one-probe*: one probe model's hardware, "
             "as `make benchmark`'s data"
             + (" (another distribution than the calibration's)." if calset == "calibration" else "."), "",
             "| test set | sweeps | true drift below p90 | mean p90 (mm) | mean true final drift (mm) | p90 / drift | mean drift rate (%) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['set']} | {r['sweeps']} | {100 * r['coverage']:.0f} % | {r['mean_p90_mm']:.2f} | "
                     f"{r['mean_drift_mm']:.2f} | {r['ratio']:.2f} | {r['drift_rate']:.1f} |")
    if args.loo:
        lines += ["", f"Leave-one-out over the {fitted['n_sweeps']} calibration sweeps (each sweep's band fitted on the "
                  "others, 200 draws; the test sets unused): how the default form was chosen. The difference to the "
                  "form before: 5-95 % of 2000 bootstrap resamples of the sweeps; the band's spread: std / mean of "
                  "the held-out sweeps' p90.", "",
                  "| band form | true drift below p90 | mean p90 / mean true drift | difference to the form before "
                  "| band's spread over sweeps |", "|---|---|---|---|---|"]
        loo, correlations = loo_rows(work, mwork, calibration=calset)
        lines += [f"| {r['form']} | {100 * r['coverage']:.0f} % | {r['ratio']:.2f} | "
                  f"{r['diff_interval'][0]:+.2f} .. {r['diff_interval'][1]:+.2f} | {100 * r['band_cv']:.0f} % |"
                  for r in loo]
        lines += ["", "The calibration sweeps' true final drift, correlation with: " + ", ".join(
            f"{k} {v:+.2f}" for k, v in correlations.items()) + "."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
