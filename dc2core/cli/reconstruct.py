"""dc2 reconstruct: untracked sweep -> volume, segmentation, trajectory, report."""
from __future__ import annotations

NAME = "reconstruct"
HELP = "reconstruct a freehand sweep without tracking (DC2-Net) into a volume and segmentation"
DESCRIPTION = (
    "Estimate the probe motion from the images alone (DC2-Net by default, or any motion estimator "
    "file), compound the frames into a volume, pose the prostate masks (given, or predicted by the "
    "bundled segmentation network) on the same grid, and write volume, segmentation, trajectory.csv, "
    "trajectory.igs.mha and report.json. When the input carries tracking, the report also holds the "
    "paper's metrics against it (the tracking is never used for the reconstruction itself)."
)


def add_reconstruction_options(p, *, overwrite: bool = True):
    """The options shared by `reconstruct` and `batch`, derived from dc2core.options.Options."""
    from .. import options as o
    from ..progress import add_progress_argument

    o.add_arguments(p, o.INPUT + o.PLUS + o.MOTION + o.VOLUME + o.SEGMENTATION + o.OUTPUT)
    o.add_common_flags(p, overwrite=overwrite)
    add_progress_argument(p)


def configure(p):
    from .. import options as o

    p.add_argument("input", help="sweep file: PLUS .igs.mha/.seq.mha/.mhd/.igs.nrrd, Slicer .seq.nrrd, TUS-REC .h5, "
                                 "NIfTI frame stack, video, PNG folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--masks", default=None, help="per-frame prostate masks (sequence file or PNG folder)")
    o.add_arguments(p, o.SWEEP_FILES)  # one sweep's own files: not shared with `dc2 batch` (its manifest has them)
    add_reconstruction_options(p)


def print_trust(report: dict, progress_format: str) -> None:
    """The trust verdict on stderr: one line when doubtful (a "message" event in jsonl mode)."""
    import json
    import sys

    t = report.get("trust") or {}
    if t.get("verdict") != "doubtful":
        return
    text = "dc2: trust: doubtful: " + "; ".join(t["reasons"])
    sys.stderr.write((json.dumps({"event": "message", "text": text}) if progress_format == "jsonl" else text) + "\n")


def print_summary(args, rec) -> None:
    """The trust verdict (stderr) and the one-line JSON summary on stdout (or a "done" event in jsonl mode)."""
    import json
    import sys

    r = rec.report
    print_trust(r, args.progress_format)
    summary = {"out": str(rec.out_dir), "frames": r["frames"], "sweep_length_mm": round(r["sweep_length_mm"], 2),
               "sweep_angle_deg": round(r["sweep_angle_deg"], 1),
               "prostate_volume_cc": r["prostate_volume_cc"], "trust": r["trust"]["verdict"],
               "seconds": round(r["timings_s"]["total"], 2)}
    if r.get("uncertainty"):
        summary["final_drift_mm_p90"] = round(r["uncertainty"]["final_drift_mm_p90"], 2)
    m = r.get("metrics_vs_tracking", {})
    summary.update({k: m[k] for k in ("final_drift_mm", "drift_rate_percent", "dice") if k in m})
    if args.progress_format == "jsonl":
        sys.stderr.write(json.dumps({"event": "done", **summary}) + "\n")
    else:
        print(json.dumps(summary))


def run(args) -> int:
    from ..options import from_args
    from ..pipeline import reconstruct
    from ..progress import Progress

    opts = from_args(args)
    rec = reconstruct(args.input, opts, masks=args.masks or "auto", out_dir=args.out,
                      progress=Progress(args.progress_format))
    print_summary(args, rec)
    return 0
