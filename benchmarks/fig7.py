"""Fig. 7 analog of the paper: test sweeps reconstructed with the tracked trajectory and with
the trajectories two methods estimated, side by side (volume slices and the prostate surface).

Every panel of one case is compounded on the same grid (one that holds all the trajectories,
0.5 mm voxels), the estimated trajectories anchored at the first tracked pose as in
``dc2 evaluate``, and the prostate is the simulator's per-frame masks posed with that
trajectory, so the picture shows what the trajectory error alone does to the volume and the
gland. Used by ``benchmarks/paper_tables.py``; rendered off-screen with pyvista.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

VOXEL_MM = 0.5
MAX_VOXELS = 60e6    # a panel holds its image and coverage (float32): about 0.5 GB each at the limit


def estimated_poses(motion_csv, anchor: np.ndarray) -> np.ndarray:
    """(T, 4, 4) poses from an evaluation's ``motion/CASE.csv`` (columns ``pred_*``, mm / deg)."""
    from dc2core.geometry import integrate

    m = np.loadtxt(motion_csv, delimiter=",", skiprows=1, ndmin=2)
    if m.shape[1] != 12:
        raise ValueError(f"{motion_csv}: expected 12 columns (true_*, pred_*), got {m.shape[1]}")
    return integrate(m[:, 6:], anchor=anchor)


def case_panels(sweep, trajectories: dict) -> list[dict]:
    """``{title: (T, 4, 4) poses}`` -> render panels on one common grid (first title first)."""
    from dc2core.compounding import CompoundConfig, compound, compound_masks
    from dc2core.evaluation import common_grid

    grid = common_grid(sweep, list(trajectories.values()), spacing_mm=VOXEL_MM, field=sweep.field)
    if np.prod(grid.size, dtype=np.float64) > MAX_VOXELS:
        from dc2core.errors import ResourceError

        raise ResourceError(f"the grid holding every trajectory would have {np.prod(grid.size, dtype=np.float64):.3g} "
                            f"voxels at {VOXEL_MM} mm (limit {MAX_VOXELS:.0e}): an estimate is far off")
    panels = []
    for title, poses in trajectories.items():
        vol = compound(sweep, poses, config=CompoundConfig(spacing_mm=VOXEL_MM), grid=grid)
        seg = None
        if sweep.masks is not None:
            seg = compound_masks(sweep.masks, poses, grid, sweep.spacing, field=sweep.field)
        panels.append({"title": title, "volume": vol.image, "grid": grid, "segmentation": seg})
    return panels


def plot_fig7(data_dir, eval_dirs: dict, cases: list[str], out_dir, *, prefix: str = "fig7") -> list[Path]:
    """One PNG per case: "Tracked (truth)" then one panel per ``{label: evaluation folder}``.

    Returns the written paths (a case missing from an evaluation is skipped).
    """
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest
    from dc2core.render import render_panels

    rows = {r["case"]: r for r in read_manifest(data_dir)}
    out = []
    for case in cases:
        csvs = {lab: Path(d) / "motion" / f"{case}.csv" for lab, d in eval_dirs.items()}
        if case not in rows or not all(p.exists() for p in csvs.values()):
            continue
        row = rows[case]
        sweep = read_sweep(row["path"], masks=row.get("mask_path") or "auto")
        traj = {"Tracked (truth)": sweep.poses}
        traj.update({lab: estimated_poses(p, sweep.poses[0]) for lab, p in csvs.items()})
        path = Path(out_dir) / f"{prefix}_{case}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        render_panels(case_panels(sweep, traj), path, window=(600 * len(traj), 600))
        out.append(path)
    return out
