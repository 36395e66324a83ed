"""3D prostate segmentation with the bundled network, against the phantom (issue 8's figures).

For every test case of a simulated dataset: per-frame probabilities from the bundled
segmentation network, posed with the *tracked* poses on a 0.5 mm grid (largest component,
holes filled); compared with the true masks posed the same way (3D Dice) and with the
phantom's true gland volume (``prostate_cc`` in the manifest). The given-mask reconstruction's
volume is listed too, so sweep coverage (a sweep that misses part of the gland) is not
mistaken for segmentation error.

    python -m benchmarks.segmentation_3d --data data/bundled --split test
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--voxel", type=float, default=0.5)
    ap.add_argument("--model", default=None, help="segmentation checkpoint (default: the bundled one)")
    ap.add_argument("--no-mirror", action="store_true",
                    help="run the network once per frame, without the mirrored pass dc2 averages in by default")
    ap.add_argument("--no-zoom", action="store_true",
                    help="the whole frame only, without the zoomed pass on frames coarser than the training frames")
    args = ap.parse_args(argv)

    from dc2core.compounding import compound_masks, grid_for_sweep
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest
    from dc2core.metrics import segmentation_metrics
    from dc2core.runtime import setup_torch
    from dc2core.segmentation import load_segmentation_model, predict_probabilities

    setup_torch()
    model = load_segmentation_model(args.model)
    rows = [r for r in read_manifest(args.data) if r["split"] == args.split]
    out = []
    print("| case | phantom cc | given-mask cc | predicted cc | error vs phantom (cc) | 3D Dice vs given |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        s = read_sweep(r["path"], masks=r["mask_path"])
        grid = grid_for_sweep(s, s.poses, spacing=args.voxel)
        ref = compound_masks(s.masks, s.poses, grid, s.spacing, field=s.field)
        probs = predict_probabilities(model, s, mirror=not args.no_mirror, zoom=not args.no_zoom)
        pred = compound_masks(probs, s.poses, grid, s.spacing, field=s.field,
                              largest_component=True)
        m = segmentation_metrics(ref, pred, float(np.prod(grid.spacing)))
        phantom = float(r["prostate_cc"]) if r.get("prostate_cc") else float("nan")  # simulator manifests have it
        out.append((phantom, m["volume_true_cc"], m["volume_pred_cc"], m["dice"]))
        print(f"| {r['case']} | {phantom:.1f} | {m['volume_true_cc']:.1f} | {m['volume_pred_cc']:.1f} | "
              f"{m['volume_pred_cc'] - phantom:+.1f} | {m['dice']:.3f} |")
    a = np.array(out)
    if np.isnan(a[:, 0]).any():
        print(f"\nmean over {len(a)} cases: 3D Dice {a[:, 3].mean():.3f} ± {a[:, 3].std():.3f}; "
              f"|predicted - given-mask| {np.abs(a[:, 2] - a[:, 1]).mean():.2f} cc (no phantom volume in the manifest)")
        return 0
    print(f"\nmean over {len(a)} cases: 3D Dice {a[:, 3].mean():.3f} ± {a[:, 3].std():.3f}; "
          f"|predicted - phantom| {np.abs(a[:, 2] - a[:, 0]).mean():.2f} ± {np.abs(a[:, 2] - a[:, 0]).std():.2f} cc; "
          f"|given-mask - phantom| {np.abs(a[:, 1] - a[:, 0]).mean():.2f} cc (sweep coverage); "
          f"|predicted - given-mask| {np.abs(a[:, 2] - a[:, 1]).mean():.2f} cc")
    return 0


if __name__ == "__main__":
    sys.exit(main())
