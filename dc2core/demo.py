"""`make demo`: simulate a transrectal sweep, reconstruct it with the bundled DC2-Net
model *without* its tracking, compare with the ground truth, and draw a picture.

Writes ``demo-output/``: the simulated input (``input/``), the sensorless reconstruction
(``dc2/``: volume, segmentation, trajectory, report), the tracked ground-truth
reconstruction (``ground_truth/``) and ``reconstruction.png``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

DEMO_SEED = 20231


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="demo-output")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=DEMO_SEED)
    ap.add_argument("--no-render", action="store_true")
    args = ap.parse_args(argv)

    from .errors import DC2Error

    try:
        return _run(args)
    except DC2Error as e:
        print(f"dc2 demo: error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import numpy as np

    from .compounding import compound, compound_masks, grid_for_sweep
    from .io import write_plus_metafile
    from .io.itk import write_image
    from .progress import Progress
    from .pipeline import reconstruct
    from .report import sweep_angle_deg
    from .runtime import setup_torch
    from .simulate import simulate_sweep

    setup_torch()
    out = Path(args.out)
    if out.exists():  # the demo's own output folder: replaced on every run
        shutil.rmtree(out)
    (out / "input").mkdir(parents=True)
    t0 = time.perf_counter()
    # The frame size the bundled model was trained on (dc2core/weights/README.md): a sweep from
    # another probe setting still works, with a warning that it is outside the training range.
    sweep = simulate_sweep(args.seed, n_frames=args.frames, height=240, width=320)
    write_plus_metafile(sweep, out / "input" / "demo.igs.mha")
    write_plus_metafile(sweep.with_(frames=sweep.masks, masks=None), out / "input" / "demo_mask.igs.mha")
    print(f"[demo] simulated a {sweep.n_frames}-frame transrectal sweep {sweep.shape[1]}x{sweep.shape[0]} px "
          f"({sweep.spacing[0]:.3f} x {sweep.spacing[1]:.3f} mm/px, prostate "
          f"{sweep.meta['prostate_cc']:.1f} cc) in {time.perf_counter() - t0:.1f} s")

    t0 = time.perf_counter()
    rec = reconstruct(out / "input" / "demo.igs.mha", out_dir=out / "dc2", anchor="first-pose",
                      progress=Progress("auto"))
    print(f"[demo] sensorless reconstruction (DC2-Net + in-plane registration, tracking not used) in {time.perf_counter() - t0:.1f} s "
          f"-> {out / 'dc2'}")

    # Ground truth: the same frames compounded with the simulator's true poses, on the same grid.
    gt_dir = out / "ground_truth"
    gt_dir.mkdir()
    grid = grid_for_sweep(sweep, sweep.poses)
    gt = compound(sweep, sweep.poses, grid=grid)
    gt_seg = compound_masks(sweep.masks, sweep.poses, grid, sweep.spacing, field=sweep.field)
    write_image(gt.image, gt.grid, gt_dir / "volume.nii.gz")
    write_image(gt_seg, gt.grid, gt_dir / "segmentation.nii.gz")

    m = rec.report.get("metrics_vs_tracking", {})
    print("[demo] against the simulator's ground truth:")
    for key, unit in (("distance_error_mm", "mm"), ("frame_error_mm", "mm"), ("final_drift_mm", "mm"),
                      ("drift_rate_percent", "%"), ("dice", ""), ("volume_error_cc", "cc")):
        if key in m:
            print(f"         {key:<20} {m[key]:8.3f} {unit}")
    print(f"         sweep length        {rec.report['sweep_length_mm']:8.2f} mm (estimated)")
    print(f"         sweep angle         {rec.report['sweep_angle_deg']:8.2f} deg (estimated), "
          f"{sweep_angle_deg(sweep.poses):.2f} deg (true)")
    if "final_drift_mm" in m:  # what the angle gives when it is known from outside the images
        from .evaluation import evaluate_sweep
        from .pipeline import with_sweep_angle

        known = evaluate_sweep(sweep, with_sweep_angle(rec.estimate, sweep_angle_deg(sweep.poses)).params)
        print(f"         with the true angle given (--sweep-angle {sweep_angle_deg(sweep.poses):.2f}): final drift "
              f"{known['final_drift_mm']:.3f} mm, drift rate {known['drift_rate_percent']:.3f} %")
    if rec.report["prostate_volume_cc"] is not None:
        print(f"         prostate volume     {rec.report['prostate_volume_cc']:8.2f} cc (estimated), "
              f"{gt_seg.sum() * np.prod(gt.grid.spacing) / 1000:.2f} cc (ground-truth reconstruction)")
    u, trust = rec.report.get("uncertainty"), rec.report["trust"]
    if u:
        print(f"         drift band (p90)    {u['final_drift_mm_p90']:8.2f} mm at the last frame "
              f"(true: {m.get('final_drift_centre_mm', float('nan')):.2f} mm)")
    print(f"[demo] trust: {trust['verdict']}" + (f" ({'; '.join(trust['reasons'])})" if trust["reasons"] else ""))
    if not args.no_render:
        from .render import render_panels
        from .report import frame_centre_mm

        c = np.append(frame_centre_mm(sweep), 1.0)
        estimated = {"trajectory": (rec.poses @ c)[:, :3]}
        if rec.uncertainty is not None:
            estimated["tube_mm"] = rec.uncertainty.centre_p90_mm
        png = render_panels([
            {"title": "DC2-Net + registration (no tracking), 90 % drift tube", "volume": rec.volume.image, "grid": rec.volume.grid,
             "segmentation": rec.segmentation, **estimated},
            {"title": "Ground truth (tracked)", "volume": gt.image, "grid": gt.grid, "segmentation": gt_seg,
             "trajectory": (sweep.poses @ c)[:, :3]},
        ], out / "reconstruction.png")
        print(f"[demo] picture: {png}")
    (out / "demo.json").write_text(json.dumps({"seed": args.seed, "frames": sweep.n_frames, "metrics": m}, indent=2))
    print("[demo] the bundled model was trained on simulated sweeps only; see dc2core/weights/README.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
