"""Tracked compounding speed: pixels pasted per second, and peak memory.

300 frames of 480 x 640 pixels (0.2 mm), a linear sweep with a slow tilt and 0.2 mm between
frames, pasted into a 0.3 mm oriented grid (hole filling off, to time the splat itself).
Target: 92 M pixels/s for nearest, 10x real time for a 30 fps 480x640 stream.
"""
from __future__ import annotations

import os
import resource
import time

import numpy as np

TITLE = "Tracked compounding"
TARGET_NEAREST = 92e6


def _sweep(t: int, h: int, w: int, fan: bool):
    from dc2core.geometry import params_to_matrix
    from dc2core.sweep import Sweep

    rng = np.random.default_rng(0)
    frames = rng.integers(1, 256, size=(t, h, w), dtype=np.uint8)
    field = None
    if fan:
        rows, cols = np.mgrid[0:h, 0:w]
        field = np.abs(cols - (w - 1) / 2) <= 0.45 * rows + 40
    k = np.arange(t)
    params = np.stack([0.3 * np.sin(k / 40), 0.1 * k, 0.2 * k, 3 * np.sin(k / 60), 2 * np.cos(k / 50), 0.02 * k], 1)
    poses = params_to_matrix(params)
    return Sweep(frames=frames, spacing=(0.2, 0.2), poses=poses, field=field)


def _time(fn, repeats: int) -> tuple[float, float]:
    """Best (wall s, CPU s) of ``repeats`` calls. The splat runs on one thread, so its CPU time is
    what it costs even when other processes share the cores (the wall time then is longer)."""
    best_wall = best_cpu = np.inf
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu


def run(quick: bool = False) -> list[dict]:
    from dc2core.compounding import CompoundConfig, compound, grid_for_sweep
    from dc2core.compounding.engine import splat
    from dc2core.runtime import setup_torch

    setup_torch()
    t, h, w = (60, 240, 320) if quick else (300, 480, 640)
    rows = []
    for fan in (False, True):
        sweep = _sweep(t, h, w, fan)
        field = sweep.field if fan else np.ones(sweep.shape, bool)
        grid = grid_for_sweep(sweep, sweep.poses, spacing=0.3, field=field)
        npix = int(field.sum()) * t
        for interp in ("nearest", "linear"):
            if fan and interp == "linear":
                continue
            run_once = lambda: splat(sweep.frames, sweep.spacing, sweep.poses, grid, field,  # noqa: E731
                                     interpolation=interp, compounding="mean")
            run_once()  # warm up (allocator, torch threads)
            dt, cpu = _time(run_once, 1 if quick else 3)
            what = "fan field, 62 % of pixels" if fan else "full frames"
            note = (f"{t} frames {h}x{w} into {grid.size[0]}x{grid.size[1]}x{grid.size[2]} at 0.3 mm; "
                    f"{dt:.2f} s wall, {cpu:.2f} s CPU; load average {os.getloadavg()[0]:.1f}")
            rows.append({"name": f"{interp} splat, {what} (wall clock)", "value": npix / dt / 1e6, "unit": "M pixels/s",
                         "target": ">= 92" if interp == "nearest" else "", "note": note})
            rows.append({"name": f"{interp} splat, {what} (per CPU second)", "value": npix / cpu / 1e6,
                         "unit": "M pixels/s", "target": ">= 92" if interp == "nearest" else "",
                         "note": "CPU time of the one splat thread: less sensitive to other load than wall time, not immune (shared caches)"})
    sweep = _sweep(t, h, w, False)
    cfg = CompoundConfig(spacing_mm=0.3, fill_holes_mm=0.0)
    t0 = time.perf_counter()
    vol = compound(sweep, config=cfg)
    rows.append({"name": "compound() end to end, nearest, no hole fill", "value": time.perf_counter() - t0, "unit": "s",
                 "note": f"grid fit + memory check + splat + mean; hit fraction {vol.hit_fraction:.2f}"})
    t0 = time.perf_counter()
    compound(sweep, config=CompoundConfig(spacing_mm=0.3, fill_holes_mm=1.0))
    rows.append({"name": "compound() with 1 mm hole filling", "value": time.perf_counter() - t0, "unit": "s"})
    from dc2core.compounding import estimate_memory

    est = estimate_memory(vol.grid, int(sweep.frames[0].size), fill_holes=True) / 2 ** 30
    rows.append({"name": "estimate_memory() for that grid (with hole filling)", "value": est, "unit": "GiB",
                 "note": "what the max_memory_gb check compares"})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    rows.append({"name": "peak resident memory of the benchmark process", "value": peak, "unit": "GiB",
                 "note": f"includes the {sweep.frames.nbytes / 2 ** 20:.0f} MiB of frames and torch itself"})
    return rows


if __name__ == "__main__":
    for r in run(quick=False):
        print(r)
