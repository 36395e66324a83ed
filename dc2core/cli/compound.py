"""dc2 compound: tracked sweep -> volume, coverage, segmentation, report (PLUS-style reconstruction)."""
from __future__ import annotations

import argparse

NAME = "compound"
HELP = "reconstruct a tracked sweep into a volume from its own poses (no network)"
DESCRIPTION = (
    "Paste every imaging-field pixel of a tracked sweep into an oriented voxel grid using the "
    "sweep's own poses, as PLUS and SlicerIGT do. Writes DIR/volume.<fmt>, DIR/coverage.<fmt>, "
    "DIR/segmentation.<fmt> (from masks given or found beside the input as NAME_mask.*, else "
    "predicted by the segmentation network) and DIR/report.json. The folder appears only when "
    "everything was written."
)


def configure(p: argparse.ArgumentParser) -> None:
    from .. import options as o
    from ..progress import add_progress_argument

    p.add_argument("input", help="tracked sweep: PLUS .igs.mha/.seq.mha/.mhd, Slicer .seq.nrrd, TUS-REC .h5, ...")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    p.add_argument("--masks", default=None,
                   help="per-frame prostate masks (default: NAME_mask.* beside the input, if present)")
    p.add_argument("--no-masks", action="store_true",
                   help="ignore masks given or found beside the input (the network segments instead)")
    p.add_argument("--poses-csv", default=None, help="per-frame frame_to_world CSV replacing the file's poses")
    o.add_arguments(p, o.INPUT + o.SWEEP_FILES + o.PLUS + ("device",) + o.VOLUME + o.SEGMENTATION + o.OUTPUT)
    o.add_common_flags(p)
    add_progress_argument(p)


def run(args) -> int:
    import json
    import sys

    from ..options import from_args
    from ..pipeline import compound_sweep
    from ..progress import Progress

    opts = from_args(args)
    masks = None if args.no_masks else (args.masks or "auto")
    rec = compound_sweep(args.input, opts, masks=masks, poses_csv=args.poses_csv, out_dir=args.out,
                         progress=Progress(args.progress_format))
    from .reconstruct import print_trust

    r = rec.report
    print_trust(r, args.progress_format)
    summary = {"out": str(args.out), "frames": r["frames"], "size": r["volume"]["size"], "trust": r["trust"]["verdict"],
               "hit_fraction": round(r["volume"]["hit_fraction"], 4), "prostate_volume_cc": r["prostate_volume_cc"],
               "seconds": round(r["timings_s"]["total"], 2)}
    if args.progress_format == "jsonl":
        sys.stderr.write(json.dumps({"event": "done", **summary}) + "\n")
    else:
        print(json.dumps(summary))
    return 0
