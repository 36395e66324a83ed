"""Realism figures and numbers of the simulator, for docs/simulator.md.

``python -m benchmarks.simulator_realism [--out docs/img] [--quick]``

Writes ``sim_frames.png`` (frames of several cases with their masks), ``sim_snr.png``
(envelope histogram of a homogeneous region against the Rayleigh law),
``sim_decorrelation.png`` (elevational decorrelation per depth), ``sim_motion.png``
(per-frame motion of each DOF over many sweeps) and prints every number as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _frames_figure(out: Path, seeds, n_frames, height, width):
    import matplotlib.pyplot as plt
    import numpy as np

    from dc2core.simulate import simulate_sweep

    fig, axes = plt.subplots(len(seeds), 3, figsize=(12, 3.1 * len(seeds)))
    infos = []
    for row, seed in enumerate(seeds):
        sw = simulate_sweep(seed, n_frames=n_frames, height=height, width=width)
        area = sw.masks.reshape(len(sw.masks), -1).sum(1)
        seen = np.flatnonzero(area > 0)
        picks = [seen[0], seen[len(seen) // 2], seen[-1]] if seen.size else [0, n_frames // 2, n_frames - 1]
        p = sw.meta["probe"]
        infos.append({"seed": seed, "prostate_cc": sw.meta["prostate_cc"], "f_mhz": round(p["center_frequency_mhz"], 2),
                      "fan_deg": round(p["fan_angle_deg"], 1), "depth_mm": round(p["depth_mm"], 1),
                      "frames_with_gland": int(seen.size), "frames": n_frames})
        for col, t in enumerate(picks):
            ax = axes[row, col]
            ax.imshow(sw.frames[t], cmap="gray", vmin=0, vmax=255)
            if sw.masks[t].any():
                ax.contour(sw.masks[t], levels=[0.5], colors="lime", linewidths=0.7)
            ax.set_title(f"seed {seed}, frame {t}/{n_frames}  ({p['center_frequency_mhz']:.1f} MHz, "
                         f"{sw.meta['prostate_cc']:.0f} cc)", fontsize=8)
            ax.axis("off")
    fig.suptitle("Simulated transrectal sweeps: first, middle and last frame showing the gland (mask in green)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "sim_frames.png", dpi=90)
    plt.close(fig)
    return infos


def _snr_figure(out: Path, height, width):
    import matplotlib.pyplot as plt
    import numpy as np

    from dc2core.simulate import ProbeConfig
    from dc2core.simulate.measure import RAYLEIGH_SNR, envelope_snr, _homogeneous, _rest_pose

    probe = ProbeConfig()
    res = envelope_snr(probe, height=height, width=width)
    sw = _homogeneous(0, probe, _rest_pose(probe)[None], height, width)
    env, beam = sw.meta["envelope"][0], sw.meta["beam"]
    sel = (beam.r > probe.radius_mm + 20) & (beam.r < probe.radius_mm + 30)
    e = env[sel][:, np.abs(beam.theta) < 0.5].ravel()
    e = e / e.mean() * np.sqrt(np.pi / 2)   # Rayleigh with sigma = 1 has mean sqrt(pi/2)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.hist(e, bins=80, density=True, alpha=0.6, label="simulated envelope (20-30 mm depth)")
    x = np.linspace(0, e.max(), 300)
    ax.plot(x, x * np.exp(-x * x / 2), "k", label="Rayleigh")
    ax.set_xlabel("envelope / (mean / sqrt(pi/2))")
    ax.set_title(f"homogeneous speckle: mean/std = {res.mean:.3f} +- {res.std:.3f} (Rayleigh {RAYLEIGH_SNR:.3f})",
                 fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sim_snr.png", dpi=100)
    plt.close(fig)
    return {"snr_mean": round(res.mean, 3), "snr_std": round(res.std, 3), "windows": res.n_windows,
            "rayleigh": round(RAYLEIGH_SNR, 3)}


def _decorrelation_figure(out: Path, height, width):
    import matplotlib.pyplot as plt
    import numpy as np

    from dc2core.simulate import ProbeConfig
    from dc2core.simulate.measure import elevational_decorrelation

    res = {}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, (label, probe) in zip(axes, [("default 6.5 MHz, focus 25 mm", ProbeConfig()),
                                          ("4 MHz, aperture 6 mm, focus 35 mm",
                                           ProbeConfig(center_frequency_mhz=4.0, elevation_aperture_mm=6.0,
                                                       elevation_focus_mm=35.0))]):
        d = elevational_decorrelation(probe, distances_mm=np.linspace(0, 3, 16), n_bands=5, height=height, width=width)
        for k, depth in enumerate(d.depths_mm):
            ax.plot(d.distances_mm, d.correlation[k], marker=".", label=f"{depth:.0f} mm: 0.5 at {d.half_distance_mm[k]:.2f} mm")
        ax.axhline(0.5, color="gray", lw=0.6)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("elevational displacement (mm)")
        ax.legend(fontsize=7, title="depth below surface", title_fontsize=7)
        res[label] = {"depths_mm": [round(float(x), 1) for x in d.depths_mm],
                      "half_correlation_mm": [round(float(x), 2) for x in d.half_distance_mm]}
    axes[0].set_ylabel("envelope correlation")
    fig.tight_layout()
    fig.savefig(out / "sim_decorrelation.png", dpi=100)
    plt.close(fig)
    return res


def _motion_figure(out: Path, n_sweeps):
    import matplotlib.pyplot as plt
    import numpy as np

    from dc2core.geometry import poses_to_params
    from dc2core.simulate.case import plan_case
    from dc2core.simulate.measure import motion_statistics

    rng = np.random.default_rng(0)
    poses = [plan_case(1000 + s, int(rng.integers(60, 301)), height=48, width=64).frame_to_world for s in range(n_sweeps)]
    stats = motion_statistics(poses)
    params = np.concatenate([poses_to_params(p) for p in poses])
    names = ("tX (mm)", "tY (mm)", "tZ (mm)", "aX (deg)", "aY (deg)", "aZ (deg)")
    fig, axes = plt.subplots(2, 3, figsize=(11, 5))
    for k, ax in enumerate(axes.ravel()):
        ax.hist(params[:, k], bins=80, range=(-1.2, 1.2))
        ax.set_title(f"{names[k]}: mean {params[:, k].mean():.3f}, std {params[:, k].std():.3f}", fontsize=8)
    fig.suptitle(f"inter-frame motion inv(F_i) F_(i+1), {n_sweeps} simulated sweeps ({len(params)} gaps)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "sim_motion.png", dpi=90)
    plt.close(fig)
    return {k: {m: round(v, 4) for m, v in d.items()} for k, d in stats.items()}


def _speed(n_frames):
    from dc2core.simulate import ProbeConfig, simulate_sweep

    simulate_sweep(0, n_frames=2, height=48, width=64)
    t0, c0 = time.perf_counter(), time.process_time()
    simulate_sweep(1, n_frames=n_frames, probe=ProbeConfig())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"frames": n_frames, "size": "480x640", "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "load_average_1min": round(load, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--quick", action="store_true", help="fewer/smaller cases (smoke run)")
    args = ap.parse_args(argv)
    from dc2core.runtime import setup_torch

    setup_torch()
    import matplotlib

    matplotlib.use("Agg")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    h, w = (128, 160) if args.quick else (480, 640)
    report = {"machine": f"{os.cpu_count()} vCPU, no GPU, Python {platform.python_version()}",
              "command": "python -m benchmarks.simulator_realism" + (" --quick" if args.quick else "")}
    report["snr"] = _snr_figure(out, h, w)
    report["decorrelation"] = _decorrelation_figure(out, h, w)
    report["motion"] = _motion_figure(out, 8 if args.quick else 40)
    report["frames"] = _frames_figure(out, [3, 8] if args.quick else [3, 8, 21], 30 if args.quick else 80, h, w)
    report["speed"] = _speed(20 if args.quick else 100)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
