"""Prostate segmentation: inference time per frame on this machine's CPU.

Uses the bundled model when it is installed (else an untrained network of the default
config: the time does not depend on the weights) on a synthetic sweep of 480x640 frames.
"""
from __future__ import annotations

import numpy as np

from .run import best_time

TITLE = "Prostate segmentation"


def _sweep(t: int, h: int, w: int):
    from dc2core.sweep import Sweep

    rng = np.random.default_rng(0)
    frames = np.clip(rng.rayleigh(40, size=(t, h, w)), 0, 255).astype(np.uint8)
    field = np.zeros((h, w), bool)
    field[:, w // 8: w - w // 8] = True
    return Sweep(frames=frames, spacing=(0.2, 0.2), field=field, name="bench")


def run(quick: bool) -> list[dict]:
    from dc2core.errors import ModelError
    from dc2core.runtime import setup_torch

    torch = setup_torch()
    from dc2core.segmentation import load_segmentation_model, new_segmentation_model, predict_probabilities
    from dc2core.segmentation.predict import predict_frame_probabilities

    try:
        model, which = load_segmentation_model(None), "bundled model"
    except ModelError:
        model, which = new_segmentation_model(), "untrained default config (no bundled model)"
    cfg = model.config
    t = 16 if quick else 64
    sweep = _sweep(t, 480, 640)
    threads = torch.get_num_threads()
    rows = []
    for th in sorted({1, threads}):
        torch.set_num_threads(th)
        s = best_time(lambda: predict_probabilities(model, sweep, batch_size=32), 1 if quick else 3)
        rows.append({"name": f"predict_probabilities, {th} thread(s)", "value": 1000 * s / t, "unit": "ms/frame",
                     "target": "< 50", "note": f"{which}; {cfg.in_channels}x{cfg.size}x{cfg.size} input, "
                                                f"{t} frames of 480x640, incl. resize, smoothing, field; the "
                                                "network run twice (the frames and their mirror, averaged: the "
                                                "default)"})
        s = best_time(lambda: predict_frame_probabilities(model, sweep, batch_size=32), 1 if quick else 3)
        rows.append({"name": f"predict_frame_probabilities, {th} thread(s)", "value": 1000 * s / t,
                     "unit": "ms/frame", "target": "< 50",
                     "note": "the same at the network's resolution, no resize back (what reconstruct uses: "
                             "compound_masks interpolates in its splat)"})
        s = best_time(lambda: predict_frame_probabilities(model, sweep, batch_size=32, mirror=False), 1 if quick else 3)
        rows.append({"name": f"predict_frame_probabilities, mirror=False, {th} thread(s)", "value": 1000 * s / t,
                     "unit": "ms/frame", "target": "< 50",
                     "note": "the network run once per frame (the default before 2026-12-24 session 17)"})
    coarse = sweep.with_(spacing=(0.3, 0.3))  # 144 x 192 mm frames: coarser than the training frames
    from dc2core.segmentation.predict import reference_extent_mm, zoom_grid

    plan = zoom_grid(coarse.shape, coarse.spacing, reference_extent_mm(model), cfg.size)
    s = best_time(lambda: predict_frame_probabilities(model, coarse, batch_size=32), 1 if quick else 3)
    rows.append({"name": f"predict_frame_probabilities, zoomed, {threads} thread(s)", "value": 1000 * s / t,
                 "unit": "ms/frame", "target": "< 50",
                 "note": f"the same frames at 0.3 mm pixels (144 x 192 mm, coarser than the training frames): "
                         f"the whole-frame pass and the zoomed one on a {plan[1] if plan else None} grid "
                         "(docs/segmentation.md, Zoom to the gland)"})
    torch.set_num_threads(threads)
    from dataclasses import replace

    from dc2core.segmentation.frames import texture_map

    tcfg = cfg if cfg.texture_mm is not None else replace(cfg, texture_mm=(1.0, 2.0))
    s = best_time(lambda: texture_map(sweep.frames, sweep.spacing, tcfg, sweep.field), 1 if quick else 3)
    rows.append({"name": "texture_map (the opt-in texture channel)", "value": 1000 * s / t, "unit": "ms/frame",
                 "target": "", "note": f"texture_mm {tcfg.texture_mm}, {t} frames of 480x640 (0.2 mm pixels), "
                                       "field known; included above when the model has the channel"})
    x = torch.zeros(32, cfg.in_channels, cfg.size, cfg.size)
    with torch.inference_mode():
        s = best_time(lambda: model.net(x), 1 if quick else 3)
    rows.append({"name": "network forward only", "value": 1000 * s / 32, "unit": "ms/frame", "target": "",
                 "note": f"batch 32, {threads} thread(s), {model.n_parameters / 1e6:.2f} M parameters"})
    if which == "bundled model":
        onnx = load_segmentation_model(None, device="cpu", backend="auto")
        if onnx.net is None:  # the export beside the bundled weights (what dc2 reconstruct runs on a CPU)
            xn = x.numpy()
            s = best_time(lambda: onnx.onnx.run(xn), 1 if quick else 3)
            rows.append({"name": "network forward only, ONNX Runtime", "value": 1000 * s / 32, "unit": "ms/frame",
                         "target": "", "note": f"batch 32, {threads} thread(s), the bundled export"})
    return rows


if __name__ == "__main__":
    for r in run(quick=True):
        print(r)
