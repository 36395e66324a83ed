"""The prostate surface (``prostate_surface.vtk``) on a default reconstruction, and the live tilt scale's cost.

    python -m benchmarks.surface_mesh --work W

Simulates one 100-frame 480 x 640 sweep (seed 3) into ``W``, runs ``dc2 reconstruct`` on it as a
user does, and reads back its segmentation and surface. Then it makes the surface again in this
process, as written (1 mm smoothing) and unsmoothed (``smoothing_mm=0``) and at the labelmap's own
voxels (``working_mm`` below the voxel: no block averaging, no smoothing), and prints each one's
triangles, size, area, enclosed volume against the labelmap's and time (best of 3). Last, the per-frame
cost of ``dc2 live``'s :class:`~dc2core.live_tracker.CausalTiltScale` at 300, 1000 and 2000 frames
(a synthetic sweep). About a minute on the project's 2-vCPU VM.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.cross_probe import dc2  # `dc2 ARGS` as a process


def _best(fn, n=3):
    out, best = None, float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, type=Path)
    args = ap.parse_args(argv)
    from dc2core.geometry import integrate
    from dc2core.io.itk import read_image
    from dc2core.live_tracker import CausalTiltScale
    from dc2core.surface import segmentation_surface, surface_summary, write_surface

    args.work.mkdir(parents=True, exist_ok=True)
    sweep = args.work / "s.igs.mha"
    if not sweep.is_file():
        dc2("simulate", "--out", sweep, "--seed", 3, "--frames", 100, "--height", 480, "--width", 640)
    out = args.work / "r"
    dc2("reconstruct", sweep, "--out", out, "--overwrite")
    report = json.loads((out / "report.json").read_text())
    labels, grid = read_image(out / report["files"]["segmentation"])
    cc = float(np.count_nonzero(labels)) * grid.voxel_volume_mm3 / 1000
    print(f"dc2 reconstruct of {sweep.name}: grid {grid.size}, voxels {grid.spacing[0]:.3f} mm, gland {cc:.2f} cc; "
          f"report surface {report['surface']}; file {(out / 'prostate_surface.vtk').stat().st_size / 1e6:.2f} MB\n")
    print("| surface | triangles | file (MB) | area (cm²) | volume / labelmap's | seconds (best of 3) |")
    print("|---|---|---|---|---|---|")
    for label, kw in (("as written (0.5 mm blocks, 1 mm smoothing)", {}),
                      ("0.5 mm blocks, unsmoothed", {"smoothing_mm": 0.0}),
                      ("the labelmap's own voxels, unsmoothed", {"smoothing_mm": 0.0,
                                                                 "working_mm": float(min(grid.spacing)) / 2})):
        poly, sec = _best(lambda kw=kw: segmentation_surface(labels, grid, **kw))
        s = surface_summary(poly)
        path = write_surface(poly, args.work / "mesh.vtk")
        print(f"| {label} | {s['triangles']} | {path.stat().st_size / 1e6:.2f} | {s['area_cm2']:.1f} | "
              f"{s['volume_cc'] / cc:.4f} | {sec:.3f} |")
    print("\n| live frames | CausalTiltScale per frame, mean (ms) | at the last frame (ms) |")
    print("|---|---|---|")
    rng = np.random.default_rng(0)
    for t in (300, 1000, 2000):
        gaps = np.tile([0.02, 0.01, 0.05, 0.2 * 300 / t, 0.01, 0.01], (t - 1, 1)) + rng.normal(0, 0.003, (t - 1, 6))
        truth = integrate(gaps)
        est = gaps.copy()
        est[:, 3] *= 0.6
        poses = integrate(est)
        c = CausalTiltScale()
        times = []
        for k in range(t):
            t0 = time.perf_counter()
            c.add(poses[k], truth[k, :3, :3])
            times.append(time.perf_counter() - t0)
        print(f"| {t} | {1e3 * np.mean(times):.2f} | {1e3 * np.mean(times[-20:]):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
