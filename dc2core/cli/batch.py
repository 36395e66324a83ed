"""dc2 batch: reconstruct many sweeps for MRI-fusion pipelines, resumably."""
from __future__ import annotations

NAME = "batch"
HELP = "reconstruct every sweep of a folder or manifest into OUT/<case>/ with a manifest.csv"
DESCRIPTION = (
    "Reconstruct every sweep of INPUT (a folder of sweep files, or a CSV with a 'path' column and "
    "optional 'case', 'mask_path', 'transforms_path' (a Slicer .seq.nrrd's transform sequence .seq.mha) and "
    "'pixel_spacing' ('SX SY' mm, for videos) columns) into "
    "OUT/<case>/, and write OUT/manifest.csv with one row per case. Finished cases are kept, "
    "half-written ones redone; one bad case never stops the others. Exit status 1 when any case failed."
)


def configure(p):
    from ..options import POS_INT
    from .reconstruct import add_reconstruction_options

    p.add_argument("input", help="folder of sweeps, or a manifest CSV")
    p.add_argument("--out", required=True, help="output folder (created; existing finished cases kept)")
    p.add_argument("--workers", type=POS_INT, default=1, help="parallel worker processes")
    p.add_argument("--redo", action="store_true", help="reconstruct finished cases again")
    p.add_argument("--recursive", action="store_true",
                   help="search a folder's subfolders at any depth (a PACS export's PATIENT/STUDY/SERIES folders, a "
                        "study's subject/sweep tree); a case is named by its path below INPUT, parts joined by '__'")
    add_reconstruction_options(p, overwrite=False)


def run(args) -> int:
    from ..batch import run_batch
    from ..options import from_args

    opts = from_args(args)
    summary = run_batch(args.input, args.out, workers=args.workers, redo=args.redo,
                        progress_format=args.progress_format, options=opts, recursive=args.recursive)
    print(f"dc2 batch: {summary['ok']} done, {summary['skipped']} already done, {summary['failed']} failed; "
          f"manifest: {summary['manifest']}")
    return 1 if summary["failed"] else 0
