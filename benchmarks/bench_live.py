"""`dc2 live`'s latency (docs/live.md; the target: a median IMAGE -> TRANSFORM latency <= 100 ms at
30 frames/s): `dc2 live` as a process, the default estimator, segmentation off, against a real
OpenIGTLink server on 127.0.0.1 (pyigtl; tests/igtl_testlib.py, the one the tests of `dc2 live`
use) that streams 60 frames of 480 x 640 at 30 frames/s (a small simulated sweep upsampled, forwards,
back and forwards again). The latency is what `dc2 live` writes in report.json (`live.latency_ms`:
from the IMAGE's last byte read off the socket to its TRANSFORM written). Three runs.
"""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

TITLE = "dc2 live: IMAGE -> TRANSFORM latency"
ROOT = Path(__file__).resolve().parents[1]


def _igtl_lib():
    spec = importlib.util.spec_from_file_location("igtl_testlib", ROOT / "tests" / "igtl_testlib.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _frames():
    import cv2
    import numpy as np

    from dc2core.geometry import params_to_matrix
    from dc2core.simulate import simulate_sweep

    sim = simulate_sweep(7, n_frames=24, height=64, width=80)
    big = np.stack([cv2.resize(f, (640, 480), interpolation=cv2.INTER_LINEAR) for f in sim.frames])
    frames = np.concatenate([big, big[::-1], big])[:60]
    s = sim.spacing[0] * 80 / 640
    r = params_to_matrix([0, 0, 0, 20.0, -35.0, 110.0])[:3, :3]
    a = np.eye(4)
    a[:3, 0], a[:3, 1], a[:3, 2], a[:3, 3] = r[:, 0] * s, r[:, 1] * s, r[:, 2], [12.0, -40.0, 7.5]
    return frames, a.astype(np.float32)


def _one_run(lib, frames, a, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_WAIT_POLICY="PASSIVE")
    with lib.server() as srv:
        proc = subprocess.Popen([sys.executable, "-m", "dc2core", "live", "--port", str(srv.port), "--out", str(out),
                                 "--progress-format", "none", "--frames", str(len(frames)), "--no-segmentation",
                                 "--voxel-size", "1.0", "--device", "cpu", "--timeout", "20"],
                                env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            srv.wait_connected(proc)
            lib.stream(srv, frames, [a] * len(frames))
            n = len(srv.wait_transforms(len(frames)))
            _, err = proc.communicate(timeout=180)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"dc2 live exited {proc.returncode}: {err[-2000:]}")
    live = json.loads((out / "report.json").read_text())["live"]
    return {"transforms": n, **live["latency_ms"]}


def run(quick: bool) -> list[dict]:
    lib = _igtl_lib()
    frames, a = _frames()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(1 if quick else 3):
            runs.append(_one_run(lib, frames, a, Path(tmp) / f"run{k}"))
    load = os.getloadavg()[0]
    med = sorted(r["median"] for r in runs)[len(runs) // 2]
    note = "; ".join(f"run {k + 1}: median {r['median']:.1f}, p95 {r['p95']:.1f}, max {r['max']:.1f} ms, "
                     f"{r['transforms']}/{len(frames)} TRANSFORMs" for k, r in enumerate(runs))
    return [{"name": "dc2 live, 480 x 640 at 30 frames/s: median latency (median of the runs)", "value": med,
             "unit": "ms", "target": "<= 100", "note": f"{note}; load average {load:.1f}"},
            {"name": "dc2 live: p95 latency (worst run)", "value": max(r["p95"] for r in runs), "unit": "ms",
             "target": "", "note": "the first full window (7 frames registered at once, the fan fitted) and its backlog"}]
