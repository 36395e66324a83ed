"""The gland as a ruler: would its length along the sweep give the elevational scale? (issue #13)

    python -m benchmarks.gland_ruler --data DATA --eval EVAL_DIR [--masks true|predicted]

``EVAL_DIR`` is a folder ``dc2 evaluate`` wrote for the tracked, masked sweeps of ``DATA`` (its
``motion/CASE.csv``). For every sweep, the gland's *length* along the sweep is how far the
gland's mean centroid (a fixed image point) moves along the sweep's mean plane normal between the
first and the last frame that show the gland (>= 20 pixels), under a trajectory, and its *width*
the largest lateral extent of the gland in a frame (mm, no trajectory needed). A gland's length
goes with its width: ``rho`` = length / width, taken as the median over the *other* sweeps' true
trajectories (leave-one-out, so a sweep never calibrates itself). The estimate's tz and αX are
then scaled by ``k = rho width / length_estimated``, and, as the second row, by ``k ** w`` with
``w`` the inverse-variance weight of that scale against the network's own (``--network-sd``,
the std of its log scale error; 0.24 from docs/results.md).

Only sweeps that cross the whole gland are used (its section in the first and last 3 frames
below 0.63 of its largest, in the masks and under both trajectories). ``--masks predicted``
uses the bundled segmentation network's p >= 0.5 (its largest 26-connected blob) instead of the
true masks. Nothing is estimated again but the segmentation; the figures come from the files.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks.drift_attribution import read_motion

MIN_PIXELS = 20


def gland_extent(masks: np.ndarray, spacing, params) -> tuple[float, float, bool] | None:
    """(width mm, length mm under the (T-1, 6) motion ``params``, whether the sweep crosses the
    whole gland) of (T, H, W) bool masks; None when fewer than 5 frames show the gland."""
    from dc2core.geometry import integrate

    sx, sy = (float(v) for v in spacing)
    area = masks.reshape(len(masks), -1).sum(axis=1)
    idx = np.flatnonzero(area >= MIN_PIXELS)
    if len(idx) < 5:
        return None
    top = float(area.max())
    whole = area[:3].mean() / top < 0.63 and area[-3:].mean() / top < 0.63
    width = max((np.ptp(np.flatnonzero(f.any(axis=0))) + 1) * sx for f in masks[idx])
    rows, cols = np.nonzero(masks[idx].any(axis=0))
    point = np.array([cols.mean() * sx, rows.mean() * sy, 0.0, 1.0])
    poses = integrate(params)
    first, last = poses[idx[0]], poses[idx[-1]]
    normal = first[:3, 2] + last[:3, 2]
    normal /= np.linalg.norm(normal)
    return float(width), abs(float((last @ point - first @ point)[:3] @ normal)), bool(whole)


def scaled(est: np.ndarray, k: float) -> np.ndarray:
    """The estimate with its out-of-plane push (tz) and tilt (αX) scaled by ``k``."""
    out = np.array(est, dtype=np.float64, copy=True)
    out[:, 2] *= k
    out[:, 3] *= k
    return out


def predicted_masks(sweep) -> np.ndarray:
    from dataclasses import replace

    from dc2core.compounding.morphology import largest26
    from dc2core.segmentation.volume import start_segmentation

    pending = start_segmentation(replace(sweep, masks=None), mode="predict", background=False)
    return largest26(np.asarray(pending._probs) >= 0.5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="the dataset dc2 evaluate ran on (tracked, with masks)")
    ap.add_argument("--eval", required=True, help="the dc2 evaluate output folder")
    ap.add_argument("--masks", choices=("true", "predicted"), default="true")
    ap.add_argument("--network-sd", type=float, default=0.24,
                    help="std of the estimator's log scale error, for the weighted row (default 0.24)")
    args = ap.parse_args(argv)

    from scipy.stats import wilcoxon

    from dc2core.geometry import integrate
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest
    from dc2core.metrics import trajectory_metrics
    from dc2core.runtime import setup_torch

    setup_torch()
    recs = []
    for row in read_manifest(Path(args.data)):
        motion = Path(args.eval) / "motion" / f"{row['case']}.csv"
        if not motion.is_file() or not row.get("mask_path"):
            continue
        true, est = read_motion(motion)
        s = read_sweep(row["path"], masks=row["mask_path"])
        masks = s.masks.astype(bool) if args.masks == "true" else predicted_masks(s)
        e, t = gland_extent(masks, s.spacing, est), gland_extent(masks, s.spacing, true)
        if e is None or t is None or not (e[2] and t[2]):
            continue
        recs.append({"case": row["case"], "sweep": s, "true": true, "est": est, "width": e[0], "length": e[1],
                     "length_true": t[1]})
    if len(recs) < 3:
        print(f"gland_ruler: {len(recs)} sweeps cross the whole gland; at least 3 are needed", file=sys.stderr)
        return 1

    def drift(r, params):
        return float(trajectory_metrics(integrate(r["true"]), integrate(params), spacing=r["sweep"].spacing,
                                        frame_shape=r["sweep"].shape)["drift_rate_percent"])

    ratios = np.array([r["length_true"] / r["width"] for r in recs])
    rows = []
    for i, r in enumerate(recs):
        others = np.delete(ratios, i)
        rho, sd = float(np.median(others)), float(np.std(np.log(others)))
        w = (1 / sd ** 2) / (1 / sd ** 2 + 1 / args.network_sd ** 2)
        k = rho * r["width"] / r["length"]
        rows.append([drift(r, r["est"]), drift(r, scaled(r["est"], k)), drift(r, scaled(r["est"], k ** w)),
                     k, r["length_true"] / r["length"]])
    a = np.array(rows)
    print(f"{len(recs)} sweeps cross the whole gland ({args.masks} masks); length / width {ratios.mean():.3f}, "
          f"spread {ratios.std() / ratios.mean():.3f}")
    print(f"log error of the scale at the gland, std: the estimate {np.std(np.log(a[:, 4])):.3f}, "
          f"the ruler {np.std(np.log(a[:, 3] / a[:, 4])):.3f}; r(ruler, ideal) {np.corrcoef(a[:, 3], a[:, 4])[0, 1]:.2f}")
    print("| trajectory | mean drift rate (%) | better than as estimated | p (Wilcoxon) |")
    print("|---|---|---|---|")
    print(f"| as estimated | {a[:, 0].mean():.2f} | - | - |")
    for j, name in ((1, "scaled by the ruler"), (2, "scaled by the ruler and the estimate, weighted")):
        print(f"| {name} | {a[:, j].mean():.2f} | {int((a[:, j] < a[:, 0]).sum())} of {len(a)} | "
              f"{wilcoxon(a[:, j], a[:, 0]).pvalue:.2g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
