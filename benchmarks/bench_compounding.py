"""Tracked compounding speed: pixels pasted per second, and peak memory.

300 frames of 480 x 640 pixels (0.2 mm), a linear sweep with a slow tilt and 0.2 mm between
frames, pasted into a 0.3 mm oriented grid (hole filling off, to time the splat itself; the
1 mm hole filling is timed on its own and end to end). The splat is compiled numba code: the
first call in a process compiles it or loads it from numba's cache, which is timed separately
(in fresh subprocesses, with an empty and with the normal cache) and kept out of the rates.
Target: 92 M pixels/s for nearest, 10x real time for a 30 fps 480x640 stream.
"""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


_FIRST_CALL = """
import time
t0 = time.perf_counter()
import numpy as np
from dc2core.compounding import Grid
from dc2core.compounding.engine import fill_holes, splat
g = Grid(np.zeros(3), np.ones(3), np.eye(3), (4, 4, 4))
fr = np.full((1, 2, 2), 9, np.uint8)
pose = np.eye(4)[None]
field = np.ones((2, 2), bool)
v, w = splat(fr, (1.0, 1.0), pose, g, field)
fill_holes(v, w, (1, 1, 1))
splat(fr, (1.0, 1.0), pose, g, field, interpolation="linear")
print(time.perf_counter() - t0)
"""


def _first_call_s(cold: bool) -> float:
    """Seconds for a fresh process to import the engine and make its first nearest splat, hole
    fill and linear splat: with ``cold`` an empty numba cache (a full compile), else the cache
    as it is (normally: loading compiled code from __pycache__)."""
    env = dict(os.environ)
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as tmp:
        if cold:
            env["NUMBA_CACHE_DIR"] = tmp  # numba looks here before __pycache__
        out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, cwd=tmp, capture_output=True,
                             text=True, check=True)
    return float(out.stdout.split()[-1])


def _time(fn, repeats: int) -> tuple[float, float]:
    """Best (wall s, CPU s) of ``repeats`` calls. The splat runs on one thread, so its CPU time is
    what it costs even when other processes share the cores (the wall time then is longer); the
    final division and hole filling may use numba's threads (CPU time then adds them up)."""
    best_wall = best_cpu = np.inf
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu


def run(quick: bool = False) -> list[dict]:
    from dc2core.compounding import CompoundConfig, compound, grid_for_sweep
    from dc2core.compounding.engine import fill_holes, splat

    t, h, w = (60, 240, 320) if quick else (300, 480, 640)
    rows = []
    cold, warm = _first_call_s(True), _first_call_s(False)
    rows.append({"name": "first call in a fresh process, empty numba cache (compile)", "value": cold, "unit": "s",
                 "note": "import + nearest splat + hole fill + linear splat of a tiny sweep; once per install "
                         "(numba caches the machine code)"})
    rows.append({"name": "first call in a fresh process, cached kernels", "value": warm, "unit": "s",
                 "note": "the same with the kernels loaded from numba's cache (every later process)"})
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
            run_once()  # warm up: compile or load the kernels for these types (timed above)
            dt, cpu = _time(run_once, 1 if quick else 3)
            what = "fan field, 62 % of pixels" if fan else "full frames"
            note = (f"{t} frames {h}x{w} into {grid.size[0]}x{grid.size[1]}x{grid.size[2]} at 0.3 mm; "
                    f"{dt:.2f} s wall, {cpu:.2f} s CPU; load average {os.getloadavg()[0]:.1f}")
            rows.append({"name": f"{interp} splat, {what} (wall clock)", "value": npix / dt / 1e6, "unit": "M pixels/s",
                         "target": ">= 92" if interp == "nearest" else "", "note": note})
            rows.append({"name": f"{interp} splat, {what} (per CPU second)", "value": npix / cpu / 1e6,
                         "unit": "M pixels/s", "target": ">= 92" if interp == "nearest" else "",
                         "note": "CPU time (the splat is one thread; the final division may use two): less "
                                 "sensitive to other load than wall time, not immune (shared caches)"})
            if interp == "nearest" and not fan:
                value, weight = run_once()
                half = np.rint(1.0 / grid.spacing).astype(int)[::-1]
                fill_holes(value[:8].copy(), weight[:8], half)  # compile / load
                images = [value.copy() for _ in range(2)]  # fill_holes works in place
                it = iter(images)
                fdt, fcpu = _time(lambda: fill_holes(next(it), weight, half), 2)
                del images
                rows.append({"name": "1 mm hole filling alone (nearest result above)", "value": fdt, "unit": "s",
                             "note": f"{fcpu:.2f} s CPU; holes {np.mean(weight == 0):.0%} of the grid; "
                                     f"load average {os.getloadavg()[0]:.1f}"})
                del value, weight
    sweep = _sweep(t, h, w, False)
    reps = 1 if quick else 3
    cfg = CompoundConfig(spacing_mm=0.3, fill_holes_mm=0.0)
    vol = compound(sweep, config=cfg)
    hit = vol.hit_fraction
    del vol
    dt, cpu = _time(lambda: compound(sweep, config=cfg), reps)
    rows.append({"name": "compound() end to end, nearest, no hole fill", "value": dt, "unit": "s",
                 "note": f"best of {reps}: field detection + grid fit + memory check + splat + mean; {cpu:.2f} s CPU; "
                         f"hit fraction {hit:.2f}; {sweep.frames.size / dt / 1e6:.0f} M pixels/s; "
                         f"load average {os.getloadavg()[0]:.1f}"})
    cfg = CompoundConfig(spacing_mm=0.3, fill_holes_mm=1.0)
    dt, cpu = _time(lambda: compound(sweep, config=cfg), reps)
    rows.append({"name": "compound() with 1 mm hole filling (the default)", "value": dt, "unit": "s",
                 "note": f"best of {reps}; {cpu:.2f} s CPU; load average {os.getloadavg()[0]:.1f}"})
    from dc2core.compounding import estimate_memory

    est = estimate_memory(grid_for_sweep(sweep, sweep.poses, spacing=0.3), int(sweep.frames[0].size),
                          fill_holes=True) / 2 ** 30
    rows.append({"name": "estimate_memory() for that grid (with hole filling)", "value": est, "unit": "GiB",
                 "note": "what the max_memory_gb check compares"})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    rows.append({"name": "peak resident memory of the benchmark process", "value": peak, "unit": "GiB",
                 "note": f"includes the {sweep.frames.nbytes / 2 ** 20:.0f} MiB of frames, several grids' "
                         "results alive at once and numba itself"})
    return rows


if __name__ == "__main__":
    for r in run(quick=False):
        print(r)
