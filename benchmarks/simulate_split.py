"""Simulate only one split of a ``dc2 simulate-dataset`` plan (the same cases, files and manifest rows
that the full command would make for that split), e.g. the test patients of ``make weights``'s dataset:

    python -m benchmarks.simulate_split --out /tmp/bundled-test --split test --patients 48 --seed 2023 \\
        --frames 80 140 --height 240 --width 320 [--workers 2]
    python -m benchmarks.segmentation_3d --data /tmp/bundled-test --split test [--model M]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--split", default="test", choices=("train", "val", "test"))
    ap.add_argument("--patients", type=int, required=True)
    ap.add_argument("--sweeps-per-patient", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, nargs=2, default=[60, 300])
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    from dc2core.io.manifest import write_manifest
    from dc2core.simulate.dataset import MANIFEST_FIELDS, _case_done, _run_case, plan_dataset

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = [s for s in plan_dataset(args.patients, args.sweeps_per_patient, args.seed, frames=tuple(args.frames),
                                     height=args.height, width=args.width) if s.split == args.split]
    todo = [(s, str(out)) for s in specs if _case_done(out, s.name) is None]
    if args.workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(args.workers, len(todo))) as pool:
            list(pool.imap_unordered(_run_case, todo))
    else:
        for t in todo:
            _run_case(t)
    done = {s.name: _case_done(out, s.name) for s in specs}
    write_manifest(out / "manifest.csv", MANIFEST_FIELDS, (
        {"case": s.name, "patient": s.patient, "split": s.split, "path": done[s.name]["path"],
         "mask_path": done[s.name]["mask_path"], "frames": done[s.name]["frames"],
         "prostate_cc": done[s.name]["prostate_cc"]} for s in specs))
    print(f"{out / 'manifest.csv'}: {len(specs)} {args.split} cases")
    return 0


if __name__ == "__main__":
    sys.exit(main())
