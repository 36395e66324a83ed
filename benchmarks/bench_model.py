"""DC2-Net speed: training samples/s and inference windows/s of both presets on this machine.

Training: forward + three losses + backward + Adam step on a random case-wise batch.
Inference: forward in ``inference_mode``. ``channels_last_3d`` as configured (on), and the
small preset also without it. Peak resident memory from ``resource.getrusage``.
"""
from __future__ import annotations

import resource
import time

TITLE = "DC2-Net speed"


def _measure(cfg, *, batch: int, iters: int, train: bool, channels_last: bool = True) -> tuple[float, float]:
    """(wall, CPU) seconds per sample, medians over ``iters`` timed iterations after one warm-up.

    Process CPU time is robust to other jobs sharing the machine (it equals wall time on one
    free core; two free cores make wall time up to ~2x shorter).
    """
    from dc2core.losses import DC2Loss
    from dc2core.models import build_model
    from dc2core.runtime import setup_torch

    torch = setup_torch()
    torch.manual_seed(0)
    m = cfg.model
    net = build_model(m)
    x = torch.randn(batch, 1, m.n_frames, m.size, m.size)
    if channels_last:
        net = net.to(memory_format=torch.channels_last_3d)
        x = x.contiguous(memory_format=torch.channels_last_3d)
    y = torch.randn(batch, 6)
    case = torch.arange(batch) // max(1, batch // 4)
    loss = DC2Loss(*cfg.train.loss_weights(m.method), margin=cfg.train.margin)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    times, cpu = [], []
    for k in range(iters + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        if train:
            net.train()
            out = net(x)
            opt.zero_grad()
            loss(out.motion, out.features, y, case).total.backward()
            opt.step()
        else:
            net.eval()
            with torch.inference_mode():
                net(x)
        if k:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    times.sort()
    cpu.sort()
    return times[len(times) // 2] / batch, cpu[len(cpu) // 2] / batch


def _import_seconds(module: str, reps: int = 3) -> float:
    """Median wall time of ``import module`` in a fresh interpreter (what every command pays)."""
    import subprocess
    import sys

    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    out = sorted(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                      timeout=120).stdout) for _ in range(reps))
    return out[len(out) // 2]


def _onnx_rows(iters: int) -> list[dict]:
    """The bundled network through ONNX Runtime (what `dc2 reconstruct` runs on a CPU) beside
    torch on the same windows, and what importing each costs."""
    import numpy as np

    from dc2core.checkpoint import load_inference_model, load_motion_model
    from dc2core.onnx_inference import onnx_companion

    torch_model = load_motion_model()
    if not onnx_companion(torch_model.path).is_file():
        return []
    ort_model = load_inference_model(device="cpu")
    x = np.random.default_rng(0).random((32, 1, torch_model.n_frames, torch_model.size, torch_model.size),
                                        dtype=np.float32)
    rows = []
    for name, m in (("torch", torch_model), ("ONNX Runtime", ort_model)):
        m.predict(x)
        times, cpu = [], []
        for _ in range(iters):
            t0, c0 = time.perf_counter(), time.process_time()
            m.predict(x)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        w, c = sorted(times)[len(times) // 2] / 32, sorted(cpu)[len(cpu) // 2] / 32
        rows.append({"name": f"bundled small model, {name}: inference, batch 32", "value": round(1 / w, 1),
                     "unit": "windows/s", "target": "",
                     "note": f"{w * 1000:.2f} ms/window wall, {c * 1000:.2f} ms CPU; {m.backend}"})
    for module in ("torch", "onnxruntime"):
        rows.append({"name": f"import {module} in a fresh process (median of 3)",
                     "value": round(_import_seconds(module), 3), "unit": "s", "target": "",
                     "note": "paid by every command that runs a network through it"})
    return rows


def run(quick: bool) -> list[dict]:
    from dc2core.config import preset

    rows = []
    small, paper = preset("small"), preset("paper")
    it = 2 if quick else 5
    s_train, s_train_cpu = _measure(small, batch=48, iters=it, train=True)
    rows.append({"name": "small preset (S=64, N=7): training, batch 48", "value": round(1 / s_train, 1),
                 "unit": "samples/s", "target": ">= 60 (an epoch of 3 000 segments in < 1 min)",
                 "note": f"{s_train * 1000:.1f} ms/sample wall, {s_train_cpu * 1000:.1f} ms CPU, channels_last_3d"})
    s_train_cf, s_train_cf_cpu = _measure(small, batch=48, iters=it, train=True, channels_last=False)
    rows.append({"name": "small preset: training, batch 48, contiguous (no channels_last_3d)",
                 "value": round(1 / s_train_cf, 1), "unit": "samples/s", "target": "",
                 "note": f"channels_last_3d speed-up x{s_train_cf / s_train:.2f}"})
    s_inf, s_inf_cpu = _measure(small, batch=32, iters=it, train=False)
    rows.append({"name": "small preset: inference, batch 32", "value": round(1 / s_inf, 1), "unit": "windows/s",
                 "target": ">= 100 (a 1 000-frame sweep in < 10 s)",
                 "note": f"{s_inf * 1000:.2f} ms/window wall, {s_inf_cpu * 1000:.2f} ms CPU"})
    rows += _onnx_rows(it)
    p_it = 1 if quick else 2
    p_train, p_train_cpu = _measure(paper, batch=2, iters=p_it, train=True)
    rows.append({"name": "paper preset (ResNeXt-50 32x4d, S=224, N=7): training, batch 2",
                 "value": round(1 / p_train, 3), "unit": "samples/s", "target": "GPU preset",
                 "note": f"{p_train:.2f} s/sample wall, {p_train_cpu:.2f} s CPU"})
    p_inf, p_inf_cpu = _measure(paper, batch=2, iters=p_it, train=False)
    rows.append({"name": "paper preset: inference, batch 2", "value": round(1 / p_inf, 2), "unit": "windows/s",
                 "target": "GPU preset", "note": f"{p_inf:.2f} s/window wall, {p_inf_cpu:.2f} s CPU"})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append({"name": "peak resident memory of this benchmark", "value": round(peak), "unit": "MiB",
                 "target": "< 4096", "note": "ru_maxrss"})
    return rows


if __name__ == "__main__":  # pragma: no cover
    for r in run(quick=False):
        print(r)
