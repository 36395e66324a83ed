"""dc2 reconstruct: untracked sweep -> volume, segmentation, trajectory, report."""
from __future__ import annotations

NAME = "reconstruct"
HELP = "reconstruct a freehand sweep without tracking (DC2-Net) into a volume and segmentation"
DESCRIPTION = (
    "Estimate the probe motion with DC2-Net from the images alone, compound the frames into a "
    "volume, pose the prostate masks (given, or predicted by the bundled segmentation network) on "
    "the same grid, and write volume, segmentation, trajectory.csv, trajectory.igs.mha and "
    "report.json. When the input carries tracking, the report also holds the paper's metrics "
    "against it (the tracking is never used for the reconstruction itself)."
)


def add_reconstruction_options(p):
    """Options shared by `reconstruct` and `batch` (one set of defaults)."""
    from ..progress import add_progress_argument

    p.add_argument("--model", default=None, help="motion model checkpoint (default: the bundled model)")
    p.add_argument("--anchor", choices=["frame0", "first-pose"], default="frame0",
                   help="world frame: frame 0's image frame, or the input's first tracked pose")
    p.add_argument("--spacing", type=float, default=None, help="output voxel size, mm (default from pixel spacing)")
    p.add_argument("--stride", type=int, default=1, help="sliding-window stride (default 1)")
    p.add_argument("--batch-size", type=int, default=16, help="windows per network batch")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--no-segmentation", action="store_true", help="do not produce a segmentation")
    p.add_argument("--segmentation-model", default=None, help="segmentation checkpoint (default: bundled)")
    p.add_argument("--format", choices=["nii.gz", "nii", "nrrd", "mha"], default="nii.gz")
    p.add_argument("--interpolation", choices=["nearest", "linear"], default=None,
                   help="splatting (default: CompoundConfig's, the same as dc2 compound)")
    p.add_argument("--compounding", choices=["mean", "max"], default=None,
                   help="how overlapping pixels combine (default: CompoundConfig's)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_progress_argument(p)


def configure(p):
    p.add_argument("input", help="sweep file: PLUS .igs.mha/.seq.mha/.mhd, Slicer .seq.nrrd, TUS-REC .h5, video, PNG folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--masks", default=None, help="per-frame prostate masks (sequence file or PNG folder)")
    p.add_argument("--pixel-spacing", type=float, nargs=2, metavar=("SX", "SY"), default=None,
                   help="pixel spacing in mm, for inputs that do not carry it (video, PNG)")
    add_reconstruction_options(p)


def kwargs_from_args(args) -> dict:
    return dict(
        model=args.model, anchor=args.anchor, spacing=args.spacing, stride=args.stride,
        batch_size=args.batch_size, device=args.device,
        segmentation="none" if args.no_segmentation else "auto",
        segmentation_model=args.segmentation_model, fmt=args.format,
        interpolation=args.interpolation, compounding=args.compounding, overwrite=args.overwrite,
    )


def run(args) -> int:
    import json
    import sys

    from ..io import read_sweep
    from ..progress import Progress
    from ..reconstruct import reconstruct

    progress = Progress(args.progress_format)
    kw = {"spacing": tuple(args.pixel_spacing)} if args.pixel_spacing else {}
    sweep = read_sweep(args.input, masks=args.masks if args.masks else "auto", **kw)
    rec = reconstruct(sweep, out_dir=args.out, progress=progress, **kwargs_from_args(args))
    r = rec.report
    summary = {"out": str(rec.out_dir), "frames": r["frames"], "sweep_length_mm": round(r["sweep_length_mm"], 2),
               "prostate_volume_cc": r["prostate_volume_cc"]}
    if "metrics_vs_tracking" in r:
        m = r["metrics_vs_tracking"]
        summary.update({k: m[k] for k in ("final_drift_mm", "drift_rate_percent", "dice") if k in m})
    if args.progress_format == "jsonl":
        sys.stderr.write(json.dumps({"event": "done", **summary}) + "\n")
    else:
        print(json.dumps(summary))
    return 0
