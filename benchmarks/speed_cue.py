"""How well speckle decorrelation can tell a sweep's speed, on a simulated dataset.

For every case of a ``dc2 simulate-dataset`` folder: the mean out-of-plane displacement per
frame at the centre of the network input (from the tracked poses), the mean normalised
cross-correlation of adjacent preprocessed frames (the cue a motion network has for it),
and the two-way elevational beam std of the case's probe at mid-depth. Prints the
correlations across cases: how much of the NCC is speed, and how much is the beam.

``python -m benchmarks.speed_cue DIR [DIR ...]`` (about 1 s per case here).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=(-1, -2), keepdims=True)
    b = b - b.mean(axis=(-1, -2), keepdims=True)
    return (a * b).sum((-1, -2)) / np.sqrt((a * a).sum((-1, -2)) * (b * b).sum((-1, -2)) + 1e-12)


def case_cue(sweep, size: int = 64) -> tuple[float, float]:
    """(mean |out-of-plane displacement| per frame at the input's centre in mm, mean adjacent NCC)."""
    from dc2core.preprocess import PreprocessConfig, preprocess_sweep

    x, geom = preprocess_sweep(sweep, PreprocessConfig(size=size))
    r0, c0, r1, c1 = geom.roi_pixels
    centre = np.array([(c0 + c1 - 1) / 2 * sweep.spacing[0], (r0 + r1 - 1) / 2 * sweep.spacing[1], 0.0, 1.0])
    w = sweep.poses @ centre
    step = np.einsum("ti,ti->t", w[1:, :3] - w[:-1, :3], sweep.poses[:-1, :3, 2])
    return float(np.mean(np.abs(step))), float(np.mean(_ncc(x[:-1], x[1:])))


def dataset_cue(data_dir) -> dict:
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest
    from dc2core.simulate.probe import ProbeConfig
    from dc2core.simulate.render import elevation_sigma

    speed, ncc, sigma = [], [], []
    for row in read_manifest(data_dir):
        side = json.loads(Path(row["path"]).with_name(f"{row['case']}.json").read_text())
        probe = ProbeConfig(**side["probe"])
        s, c = case_cue(read_sweep(row["path"], masks=None))
        speed.append(s)
        ncc.append(c)
        sigma.append(float(elevation_sigma(probe, 0.5 * probe.depth_mm)))
    speed, ncc, sigma = map(np.asarray, (speed, ncc, sigma))
    r = lambda a, b: float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")  # noqa: E731
    return {"cases": len(speed), "speed_mm_per_frame": [float(speed.mean()), float(speed.std())],
            "sigma_e_mm": [float(sigma.min()), float(sigma.max())],
            "r_ncc_speed": r(ncc, speed), "r_ncc_speed_over_sigma": r(ncc, speed / sigma), "r_ncc_sigma": r(ncc, sigma)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="+", help="dataset folders (manifest.csv and the sidecar JSONs)")
    args = ap.parse_args(argv)
    from dc2core.runtime import setup_torch

    setup_torch()
    for d in args.data:
        print(d, json.dumps(dataset_cue(d)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
