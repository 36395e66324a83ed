"""dc2 compound: tracked sweep -> volume, coverage, segmentation, report (PLUS-style reconstruction)."""
from __future__ import annotations

import argparse

NAME = "compound"
HELP = "reconstruct a tracked sweep into a volume from its own poses (no network)"
DESCRIPTION = (
    "Paste every imaging-field pixel of a tracked sweep into an oriented voxel grid using the "
    "sweep's own poses, as PLUS and SlicerIGT do. Writes DIR/volume.<fmt>, DIR/coverage.<fmt>, "
    "DIR/segmentation.<fmt> (when masks are given or found beside the input as NAME_mask.*) and "
    "DIR/report.json. The folder appears only when everything was written."
)


def configure(p: argparse.ArgumentParser) -> None:
    from ..progress import add_progress_argument

    p.add_argument("input", help="tracked sweep: PLUS .igs.mha/.seq.mha/.mhd, Slicer .seq.nrrd, TUS-REC .h5, ...")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    p.add_argument("--masks", default=None,
                   help="per-frame prostate masks (default: NAME_mask.* beside the input, if present)")
    p.add_argument("--no-masks", action="store_true",
                   help="ignore masks given or found beside the input (the network segments instead)")
    p.add_argument("--no-segmentation", action="store_true", help="write no segmentation at all")
    p.add_argument("--segmentation-model", default=None,
                   help="prostate segmentation checkpoint used when no masks are given (default: bundled)")
    p.add_argument("--device", default="cpu", help="device of the segmentation network: cpu, cuda")
    p.add_argument("--pixel-spacing", type=float, nargs=2, metavar=("SX", "SY"), default=None,
                   help="pixel spacing in mm, for inputs that do not carry it")
    p.add_argument("--poses-csv", default=None, help="per-frame frame_to_world CSV replacing the file's poses")
    p.add_argument("--spacing", type=float, default=None, metavar="MM",
                   help="isotropic voxel size in mm (default: mean pixel spacing)")
    p.add_argument("--interpolation", choices=["nearest", "linear"], default=None,
                   help="nearest voxel or trilinear splat (default: the library's, nearest)")
    p.add_argument("--compounding", choices=["mean", "max"], default=None, help="default: mean")
    p.add_argument("--fill-holes-mm", type=float, default=None, metavar="MM",
                   help="fill empty voxels from hits within this distance (default 1 mm; 0 = off)")
    p.add_argument("--max-memory-gb", type=float, default=None, help="refuse grids needing more (default 8)")
    p.add_argument("--format", choices=["nii.gz", "nii", "nrrd", "mha"], default="nii.gz")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--oriented", dest="oriented", action="store_true", default=True,
                   help="grid aligned with the mean frame orientation (default; tight box)")
    g.add_argument("--axis-aligned", dest="oriented", action="store_false", help="grid along the world axes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_progress_argument(p)


def config_from_args(args):
    """The CompoundConfig of the command line: unset options keep the library's defaults."""
    from dataclasses import fields

    from ..compounding import CompoundConfig

    given = {"interpolation": args.interpolation, "compounding": args.compounding,
             "fill_holes_mm": args.fill_holes_mm, "max_memory_gb": args.max_memory_gb,
             "spacing_mm": args.spacing, "oriented": args.oriented}
    names = {f.name for f in fields(CompoundConfig)}
    try:
        return CompoundConfig(**{k: v for k, v in given.items() if v is not None and k in names})
    except ValueError as e:
        from ..errors import DC2Error

        raise DC2Error(str(e)) from e


def run(args) -> int:
    import json
    import sys
    import time
    from dataclasses import asdict
    from pathlib import Path

    from ..compounding import compound
    from ..errors import SweepError
    from ..io import read_sweep
    from ..io.itk import write_volume_outputs
    from ..io.outputs import OutputDir, check_new_path
    from ..progress import Progress

    cfg = config_from_args(args)
    check_new_path(args.out, overwrite=args.overwrite)  # fail before the work, not after
    progress = Progress(args.progress_format)
    timings = {}
    t0 = time.perf_counter()
    kw = {}
    if args.pixel_spacing:
        kw["spacing"] = tuple(args.pixel_spacing)
    if args.poses_csv:
        kw["poses_csv"] = args.poses_csv
    masks = None if args.no_masks else (args.masks or "auto")
    progress.stage("read")
    sweep = read_sweep(args.input, masks=masks, **kw)
    timings["read_s"] = time.perf_counter() - t0
    if sweep.poses is None:
        raise SweepError("compound needs tracked poses, and this sweep has no tracking "
                         "(use `dc2 reconstruct` for untracked sweeps, or pass --poses-csv)", path=args.input)
    t1 = time.perf_counter()
    volume = compound(sweep, config=cfg, progress=progress)
    timings["compound_s"] = time.perf_counter() - t1
    from ..segmentation.volume import segment_on_grid

    vs = segment_on_grid(sweep, sweep.poses, volume.grid, mode="none" if args.no_segmentation else "auto",
                         model=args.segmentation_model, device=args.device, progress=progress,
                         max_memory_gb=cfg.max_memory_gb)
    seg = vs.labelmap
    if seg is not None:
        timings["segmentation_s"] = vs.seconds
    if vs.note:
        progress.message(vs.note)
    progress.stage("write")
    t3 = time.perf_counter()
    report = {
        "command": "compound", "input": str(args.input), "frames": sweep.n_frames,
        "frame_shape": list(sweep.shape), "pixel_spacing_mm": list(sweep.spacing),
        "grid": volume.grid.to_dict(), "voxel_spacing_mm": volume.grid.spacing.tolist(),
        "config": asdict(cfg), "hit_fraction": volume.hit_fraction,
        "pixels_pasted": int(volume.coverage.sum()) if cfg.interpolation == "nearest" else None,
        "prostate_volume_cc": None if seg is None else float(seg.sum() * volume.grid.voxel_volume_mm3 / 1000.0),
        "segmentation": None if seg is None else {"source": vs.source},
    }
    with OutputDir(args.out, overwrite=args.overwrite) as stage:
        report["files"] = write_volume_outputs(volume, seg, stage, args.format)
        timings["write_s"] = time.perf_counter() - t3
        timings["total_s"] = time.perf_counter() - t0
        report["timings"] = timings
        (Path(stage) / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    progress.close()
    summary = {"out": str(args.out), "frames": sweep.n_frames, "size": list(volume.grid.size),
               "hit_fraction": round(volume.hit_fraction, 4), "prostate_volume_cc": report["prostate_volume_cc"],
               "seconds": round(timings["total_s"], 2)}
    if args.progress_format == "jsonl":
        sys.stderr.write(json.dumps({"event": "done", **summary}) + "\n")
    else:
        print(json.dumps(summary))
    return 0
