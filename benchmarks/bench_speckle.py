"""The speckle-net estimator's speed (issue #13: >= 60 frames/s of 480 x 640 for registration +
network): ``predict`` on a simulated 100-frame sweep of 480 x 640 (bench_command's input), the
bundled ``dc2core/weights/speckle_net.json`` as shipped (ONNX Runtime, registration on its
320-pixel working grid), with torch instead, and with the registration at full resolution; the
registration alone beside it. Best of 3 after a warm-up.
"""
from __future__ import annotations

import dataclasses
import os

from .run import best_time

TITLE = "The speckle-net estimator (registration + patch network)"


def run(quick: bool) -> list[dict]:
    from dc2core.estimators import load_estimator
    from dc2core.estimators.registration import register_sweep, sweep_field
    from dc2core.io import read_sweep

    from .bench_command import ROOT, simulated_input

    frames = 30 if quick else 100
    sweep = read_sweep(simulated_input(frames, 11), masks=None).with_(poses=None)
    model = ROOT / "dc2core" / "weights" / "speckle_net.json"
    rows = []

    def row(label, est, note):
        sec = best_time(lambda: est.predict(sweep), 3)
        rows.append({"name": label, "value": frames / sec, "unit": "frames/s", "target": ">= 60",
                     "note": f"{1000 * sec / frames:.1f} ms a frame; {note}; backend {est.describe()['backend']}; "
                             f"load average {os.getloadavg()[0]:.1f}"})

    shipped = load_estimator(model)
    side = shipped.registration.max_side
    row("speckle-net predict, as shipped", shipped, f'registration on a {side}-pixel grid (the JSON\'s "max_side": {side})')
    torch_est = load_estimator(model)
    torch_est._session = False  # what runs where the export is missing or DC2_BACKEND=torch
    torch_est.backend = "torch"
    row("speckle-net predict, torch network", torch_est, "the same with the network in torch")
    full = load_estimator(model)
    full.registration = dataclasses.replace(shipped.registration, max_side=640)
    row("speckle-net predict, registration at full resolution", full, 'the JSON\'s "registration": {"max_side": 640}')
    fld = sweep_field(sweep)
    sec = best_time(lambda: register_sweep(sweep.frames, sweep.spacing, fld, shipped.registration), 3)
    rows.append({"name": f"registration alone ({side}-pixel grid, as shipped)", "value": frames / sec,
                 "unit": "frames/s", "target": "",
                 "note": f"{1000 * sec / frames:.1f} ms a frame; the in-plane half of the estimator"})
    return rows
