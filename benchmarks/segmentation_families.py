"""The segmentation network per appearance family, and whether the trust verdict flags its failures.

For every family of ``dc2core.simulate.appearance`` a few test sweeps are simulated (one dataset
per family, the *same* dataset seed: the same patients, probes and sweeps under every look, so
the families differ only in how they look). Each sweep is segmented as ``dc2 compound`` does it:
``dc2core.segmentation.volume.segment_on_grid(mode="predict")`` on the tracked poses (a 0.5 mm
grid), against its true masks posed on the same grid (3D Dice, volume error). Its confidence
(``dc2core.segmentation.confidence``) goes through ``dc2core.trust.verdict`` as report.json's
would; a case counts as *flagged* when the verdict gives a segmentation reason (the implausible-
volume reason is counted apart).

Then: how often a low-Dice case (< 0.7) is flagged, how often a good one is (false alarm), and
which ``(MIN_SEG_MARGIN, MIN_GLAND_FRAMES)`` would separate them, chosen on one half of the
patients (even index) and reported on both halves.

    python -m benchmarks.segmentation_families --data /tmp/dc2-segfam --cases 10 --workers 2 \\
        --json /tmp/segfam-bundled.json [--model RUN/best.safetensors] [--families NAME,...]
    python -m benchmarks.segmentation_families --records /tmp/segfam-bundled.json   # tables again
    python -m benchmarks.segmentation_families --records A.json B.json   # both runs pooled (threshold tuning)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

LOW_DICE = 0.7


def simulate(data: Path, families, cases: int, seed: int, frames, size, workers: int,
             probe_family: str | None = None, motion: str | None = None, reversals: int | None = None,
             probe_overrides: dict | None = None) -> dict:
    """``{family: dataset folder}``, each simulated (or resumed) with ``simulate_dataset``. A probe
    family brings its own sweep kind and reversals, as ``dc2 simulate-dataset --probe-family`` does
    (the abdominal probe's fan sweep; the others' freehand sweep is the default); ``motion`` and
    ``reversals``, where given, override them (as ``dc2 simulate-dataset --motion --reversals``);
    ``probe_overrides`` fix probe settings for every case (``--probe KEY=VALUE``)."""
    from dc2core.simulate import simulate_dataset
    from dc2core.simulate.probe import family_motion

    motion, reversals = family_motion(probe_family, motion, reversals)
    out = {}
    for fam in families:
        t0 = time.perf_counter()
        simulate_dataset(data / fam, cases, 1, seed, workers, frames=tuple(frames), height=size[0], width=size[1],
                         appearance=fam, probe_family=probe_family, motion=motion, reversals=reversals,
                         probe_overrides=probe_overrides)
        print(f"simulated {fam}: {cases} cases in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        out[fam] = data / fam
    return out


def evaluate_case(row: dict, family: str, model, voxel: float, mirror: bool | None = None,
                  zoom: bool | None = None) -> dict:
    """One sweep: 3D Dice and volume of the predicted segmentation, its confidence and trust reasons."""
    from dataclasses import replace

    from dc2core.compounding import compound_masks, grid_for_sweep
    from dc2core.io import read_sweep
    from dc2core.metrics import segmentation_metrics
    from dc2core.segmentation.confidence import coverage, imaging_field, segmentation_confidence
    from dc2core.segmentation.volume import segment_on_grid
    from dc2core.trust import PARTIAL_COVERAGE, verdict

    s = read_sweep(row["path"], masks=row["mask_path"])
    grid = grid_for_sweep(s, s.poses, spacing=voxel)
    truth = compound_masks(s.masks, s.poses, grid, s.spacing, field=s.field)
    seg = segment_on_grid(replace(s, masks=None), s.poses, grid, mode="predict", model=model, mirror=mirror,
                          zoom=zoom)
    m = segmentation_metrics(truth, seg.labelmap, float(np.prod(grid.spacing)))
    conf = segmentation_confidence(seg.per_frame)
    # coverage as report.json has it: at the network's resolution, with the imaging field
    field = imaging_field(s)
    cov = coverage(seg.per_frame.small >= 0.5, field=field)
    reasons = verdict({"segmentation": {"confidence": conf, "coverage": cov},
                       "prostate_volume_cc": m["volume_pred_cc"]})["reasons"]
    true_cov = coverage(s.masks.astype(bool), field=field, largest=False)  # as given outlines are judged
    return {
        "family": family, "case": row["case"], "patient": row["patient"], "frames": s.n_frames,
        "dice": m["dice"], "volume_true_cc": m["volume_true_cc"], "volume_pred_cc": m["volume_pred_cc"],
        "phantom_cc": float(row["prostate_cc"]), "margin": conf["margin"],
        "frames_with_gland_fraction": conf["frames_with_gland_fraction"], "gland_runs": conf["gland_runs"],
        "entropy_bits": conf["mean_entropy_bits"],
        "true_gland_fraction": float(s.masks.reshape(s.n_frames, -1).any(1).mean()),
        "seg_reason": any("segmentation" in r for r in reasons),
        "coverage": cov, "true_coverage": true_cov,
        "coverage_reason": any(PARTIAL_COVERAGE in r for r in reasons),
        "volume_reason": any("implausible prostate volume" in r for r in reasons),
        "zoom": (seg.model or {}).get("zoom"),
    }


def flag(rec: dict, min_margin: float, min_frames: float) -> bool:
    """The segmentation reason of ``dc2core.trust.verdict`` with these thresholds."""
    return rec["margin"] is None or rec["frames_with_gland_fraction"] < min_frames or rec["margin"] < min_margin


def rates(recs, min_margin, min_frames) -> dict:
    low = [r for r in recs if r["dice"] < LOW_DICE]
    good = [r for r in recs if r["dice"] >= LOW_DICE]
    caught = sum(flag(r, min_margin, min_frames) for r in low)
    alarms = sum(flag(r, min_margin, min_frames) for r in good)
    return {"low": len(low), "low_flagged": caught, "good": len(good), "good_flagged": alarms,
            "sensitivity": caught / len(low) if low else float("nan"),
            "false_alarm": alarms / len(good) if good else float("nan")}


def tune(recs, frames_values=None) -> tuple[float, float]:
    """The thresholds with the best balanced accuracy on ``recs`` (ties: the fewest false alarms,
    then the lowest thresholds). ``frames_values``: the MIN_GLAND_FRAMES to try; None keeps
    dc2core.trust's (the fraction of frames that show a gland is mostly the sweep's coverage: a
    sweep that starts well before the base shows a gland in fewer frames without any failure)."""
    from dc2core.trust import MIN_GLAND_FRAMES

    frames_values = [MIN_GLAND_FRAMES] if frames_values is None else frames_values
    best, key = (0.6, float(frames_values[0])), None
    for mm in np.round(np.arange(0.30, 0.96, 0.01), 2):
        for mf in frames_values:
            r = rates(recs, mm, mf)
            sens = r["sensitivity"] if r["low"] else 1.0
            spec = 1 - r["false_alarm"] if r["good"] else 1.0
            k = ((sens + spec) / 2, spec, -mm, -mf)
            if key is None or k > key:
                best, key = (float(mm), float(mf)), k
    return best


#: Bins of the part of the gland a sweep imaged (its true masks' volume over the phantom's).
COVERAGE_BINS = ((0.0, 0.7), (0.7, 0.9), (0.9, 0.95), (0.95, 1.5))


def coverage_table(recs) -> list[str]:
    """Markdown lines: how often the verdict's coverage reason (the sweep may not have imaged the
    whole gland) comes, by the part of the gland the sweep truly imaged; [] for records of older
    runs, which lack it."""
    from dc2core.trust import coverage_reasons

    recs = [r for r in recs if "coverage_reason" in r]
    if not recs:
        return []
    covered = np.array([r["volume_true_cc"] / r["phantom_cc"] for r in recs])
    said = np.array([r["coverage_reason"] for r in recs])
    given = np.array([bool(coverage_reasons(r["true_coverage"])) for r in recs])  # the true masks as given outlines
    lines = ["", "Coverage: the sweeps by the part of the gland they imaged (true masks' volume over the phantom's), "
             "and how many the verdict says may not have imaged the whole gland, with the network's segmentation "
             "and with the true masks given as outlines:", "",
             "| gland imaged | sweeps | coverage reason: predicted | given outlines |", "|---|---|---|---|"]
    for lo, hi in COVERAGE_BINS:
        inside = (covered >= lo) & (covered < hi)
        name = f">= {lo:.0%}" if hi > 1 else f"{lo:.0%}-{hi:.0%}"
        lines.append(f"| {name} | {int(inside.sum())} | {int((said & inside).sum())} | {int((given & inside).sum())} |")
    return lines


def _fmt(v, spec=".3f"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def report(recs: list[dict], label: str) -> str:
    from dc2core.trust import MIN_GLAND_FRAMES, MIN_SEG_MARGIN

    lines = [f"### {label}", "",
             "| family | cases | 3D Dice mean | min-max | volume error cc (mean abs) | margin mean | gland frames "
             "(pred / true) | flagged (seg) | low Dice (< 0.7) | low flagged | good flagged |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    fams = list(dict.fromkeys(r["family"] for r in recs))
    for fam in fams + ["all"]:
        rs = recs if fam == "all" else [r for r in recs if r["family"] == fam]
        d = np.array([r["dice"] for r in rs])
        err = np.array([abs(r["volume_pred_cc"] - r["volume_true_cc"]) for r in rs])
        mg = [r["margin"] for r in rs if r["margin"] is not None]
        rt = rates(rs, MIN_SEG_MARGIN, MIN_GLAND_FRAMES)
        gf = np.mean([r["frames_with_gland_fraction"] for r in rs])
        tf = np.mean([r["true_gland_fraction"] for r in rs])
        lines.append(f"| {'**all**' if fam == 'all' else fam} | {len(rs)} | {d.mean():.3f} | {d.min():.2f}-{d.max():.2f} | "
                     f"{err.mean():.1f} | {_fmt(float(np.mean(mg)) if mg else None, '.2f')} | {gf:.2f} / {tf:.2f} | "
                     f"{sum(r['seg_reason'] for r in rs)} | {rt['low']} | {rt['low_flagged']} | {rt['good_flagged']} |")
    lines.append("")
    even = [r for r in recs if int(r["patient"].lstrip("P")) % 2 == 0]
    odd = [r for r in recs if int(r["patient"].lstrip("P")) % 2 == 1]
    mm, mf = tune(even)
    jm, jf = tune(even, list(np.round(np.arange(0.0, 0.62, 0.02), 2)))
    cover = min(r["true_gland_fraction"] for r in recs)
    lines += ["| thresholds (MIN_SEG_MARGIN, MIN_GLAND_FRAMES) | half | low Dice flagged | good flagged |",
              "|---|---|---|---|"]
    for name, th in ((f"current ({MIN_SEG_MARGIN}, {MIN_GLAND_FRAMES})", (MIN_SEG_MARGIN, MIN_GLAND_FRAMES)),
                     (f"margin tuned on the even half ({mm:.2f}, {mf:.2f})", (mm, mf)),
                     (f"both tuned on the even half ({jm:.2f}, {jf:.2f}); true coverage here >= {cover:.2f}",
                      (jm, jf))):
        for half, rs in (("even (tuning)", even), ("odd (held out)", odd), ("all", recs)):
            r = rates(rs, *th)
            lines.append(f"| {name} | {half} | {r['low_flagged']} / {r['low']} | {r['good_flagged']} / {r['good']} |")
    lines += coverage_table(recs)
    lines += ["", f"| MIN_SEG_MARGIN (MIN_GLAND_FRAMES {MIN_GLAND_FRAMES}) | low Dice flagged: even / odd | "
              "good flagged: even / odd |", "|---|---|---|"]
    for mm_ in (0.6, 0.65, 0.7, 0.75, 0.8, 0.85):
        a, b = rates(even, mm_, MIN_GLAND_FRAMES), rates(odd, mm_, MIN_GLAND_FRAMES)
        lines.append(f"| {mm_:.2f} | {a['low_flagged']}/{a['low']} / {b['low_flagged']}/{b['low']} | "
                     f"{a['good_flagged']}/{a['good']} / {b['good_flagged']}/{b['good']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="/tmp/dc2-segfam", help="where the per-family test sweeps are (re)simulated")
    ap.add_argument("--families", default="all", help="'all', 'all-but:NAME' or NAME,NAME (default all)")
    ap.add_argument("--cases", type=int, default=10, help="sweeps (patients) per family (default 10)")
    ap.add_argument("--seed", type=int, default=9100, help="dataset seed, the same for every family (default 9100)")
    ap.add_argument("--frames", type=int, nargs=2, default=[60, 100])
    ap.add_argument("--size", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--probe-family", default=None, help="a dc2 simulate --probe-family for every case, with that "
                    "family's sweep kind (default: probe settings drawn per case, as the bundled model's "
                    "training data)")
    ap.add_argument("--probe", nargs="*", metavar="KEY=VALUE", default=[],
                    help="probe settings fixed for every case, as dc2 simulate-dataset --probe (e.g. depth_mm=30: "
                         "a depth that cuts the gland off)")
    ap.add_argument("--motion", default=None, choices=("freehand", "fan"),
                    help="sweep kind of every case (default: the probe family's, else freehand)")
    ap.add_argument("--reversals", type=int, default=None,
                    help="long reversals per sweep (default: the probe family's, else none)")
    ap.add_argument("--voxel", type=float, default=0.5)
    ap.add_argument("--model", default=None, help="segmentation checkpoint (default: the bundled one)")
    ap.add_argument("--no-mirror", action="store_true",
                    help="run the network once per frame, without the mirrored pass dc2 averages in by default")
    ap.add_argument("--no-zoom", action="store_true",
                    help="the whole frame only, without the zoomed pass dc2 makes on frames coarser than the "
                         "model's training frames")
    ap.add_argument("--label", default=None, help="title of the tables (default: the model)")
    ap.add_argument("--json", default=None, help="write the per-case records here")
    ap.add_argument("--records", nargs="+", default=None, metavar="JSON",
                    help="read per-case records from these JSON files (of --json) instead of computing; several "
                         "files (e.g. both probes' runs) give one pooled table and one threshold tuning")
    args = ap.parse_args(argv)
    label = args.label or (args.model or "bundled model (dc2core/weights/prostate_seg.safetensors)")
    if args.records:
        recs = []
        for i, f in enumerate(args.records):
            tag = "" if i == 0 else f" ({Path(f).stem})"  # the same families in another run (the other probe)
            recs += [{**r, "family": r["family"] + tag} for r in json.loads(Path(f).read_text())["records"]]
    else:
        from dc2core.io.manifest import read_manifest
        from dc2core.runtime import setup_torch
        from dc2core.simulate.appearance import parse_mix
        from dc2core.simulate.probe import parse_overrides

        setup_torch()
        dirs = simulate(Path(args.data), parse_mix(args.families), args.cases, args.seed, args.frames, args.size,
                        args.workers, args.probe_family, args.motion, args.reversals, parse_overrides(args.probe))
        recs = []
        for fam, d in dirs.items():
            for row in read_manifest(d):
                recs.append(evaluate_case(row, fam, args.model, args.voxel, mirror=not args.no_mirror,
                                          zoom=not args.no_zoom))
                r = recs[-1]
                print(f"{fam} {r['case']}: Dice {r['dice']:.3f}, margin {_fmt(r['margin'], '.2f')}, gland frames "
                      f"{r['frames_with_gland_fraction']:.2f}, flagged {r['seg_reason']}", file=sys.stderr, flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"label": label, "model": args.model, "seed": args.seed,
                                                   "probe_family": args.probe_family, "motion": args.motion,
                                                   "reversals": args.reversals, "probe": args.probe,
                                                   "mirror": not args.no_mirror,
                                                   "zoom": not args.no_zoom,
                                                   "frames": args.frames, "size": args.size, "voxel_mm": args.voxel,
                                                   "records": recs}, indent=1))
    print(report(recs, label))
    return 0


if __name__ == "__main__":
    sys.exit(main())
