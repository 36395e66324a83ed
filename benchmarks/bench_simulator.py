"""Simulator speed: one case of T frames at 480x640 (and a small-frame case), wall clock.

``python -m benchmarks.run --only bench_simulator``. Target: a 100-frame 480x640 case in
under 10 s on the project's 2-vCPU machine (no GPU).
"""
from __future__ import annotations

import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

TITLE = "Simulator"


def _time_case(seed, n_frames, height, width):
    from dc2core.simulate import ProbeConfig, simulate_sweep

    t0, c0 = time.perf_counter(), time.process_time()
    sw = simulate_sweep(seed, n_frames=n_frames, probe=ProbeConfig(), height=height, width=width)
    sw.meta["cpu_s"] = time.process_time() - c0
    return time.perf_counter() - t0, sw


def _load() -> str:
    """The 1-minute load average: wall times on a shared 2-vCPU machine depend on it."""
    return f"load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""


def run(quick: bool) -> list[dict]:
    from dc2core.runtime import setup_torch

    setup_torch()
    n = 20 if quick else 100
    rows = []
    _time_case(0, 3, 96, 128)  # warm-up (imports, first torch ops)
    # the median of 3 runs of the same case: wall times on a shared 2-vCPU VM vary by +-20 %
    runs = [_time_case(1, n, 480, 640) for _ in range(1 if quick else 3)]
    runs.sort(key=lambda r: r[0])
    times = [r[0] for r in runs]
    dt, sw = runs[len(runs) // 2]          # the median run, its CPU time with it
    rows.append(dict(name=f"{n}-frame case, 480x640, default probe (median of {len(runs)})", value=dt, unit="s",
                     target="< 10 s" if n == 100 else "",
                     note=f"runs {', '.join(f'{t:.1f}' for t in times)} s; spacing {sw.spacing[0]:.3f} mm; "
                          f"{sw.meta['cpu_s']:.1f} CPU-s; {_load()}"))
    dt2, sw2 = _time_case(2, n, 96, 128)
    rows.append(dict(name=f"{n}-frame case, 96x128", value=dt2, unit="s", target="",
                     note=f"small frames for tests/training; {sw2.meta['cpu_s']:.1f} CPU-s; {_load()}"))
    return rows


if __name__ == "__main__":
    for r in run(quick=False):
        print(r)
