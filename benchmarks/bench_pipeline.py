"""Component figures: the stages of a sensorless reconstruction inside one warm process (issue 5).

Not what a user runs: ``bench_command`` times the command itself (a fresh process, the
segmentation network, the bundled models). Here the sweep (simulated, 480x640, 100 frames) comes
with its masks, so the segmentation stage only poses them, and the process has imported
everything already; the motion models are freshly initialised ones of each preset saved and
loaded by the real checkpoint code (timing does not depend on training), so the paper preset's
cost on a CPU is measured too. Stages are the ones `report.json` records.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

TITLE = "Reconstruction stages in one warm process (component figures; 100 frames, 480x640, given masks)"


def run(quick: bool) -> list[dict]:
    from dc2core.checkpoint import save_model
    from dc2core.config import preset
    from dc2core.io import write_plus_metafile
    from dc2core.models import build_model
    from dc2core.pipeline import reconstruct
    from dc2core.runtime import setup_torch
    from dc2core.simulate import simulate_sweep

    torch = setup_torch()
    rows = []
    frames = 30 if quick else 100
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sweep = simulate_sweep(11, n_frames=frames, height=480, width=640)
        src = tmp / "case.igs.mha"
        write_plus_metafile(sweep, src, write_masks=True, compress=False)
        for name in ("small", "paper"):
            cfg = preset(name)
            torch.manual_seed(0)
            model = tmp / f"{name}.safetensors"
            save_model(model, build_model(cfg.model), cfg, label_scale=[0.1, 0.1, 0.2, 0.2, 0.1, 0.1])
            batch = 16 if name == "small" else 4
            t0 = time.perf_counter()
            rec = reconstruct(src, model=model, out_dir=tmp / f"out_{name}", anchor="first-pose", batch_size=batch,
                              evaluate=False)
            total = time.perf_counter() - t0
            t = rec.report["timings_s"]
            for stage in ("read", "load_model", "motion", "compound", "segmentation", "write"):
                if stage in t:
                    rows.append({"name": f"{name} preset: {stage}", "value": t[stage], "unit": "s"})
            fps = frames / total
            target = "" if name == "small" else "2.58 s / 100 frames on a GPU (paper)"
            rows.append({"name": f"{name} preset: reconstruct() in a warm process ({frames} frames)", "value": total,
                         "unit": "s", "target": target,
                         "note": f"{fps:.1f} frames/s, CPU, batch {batch}; not the command (see the first section)"})
    return rows
