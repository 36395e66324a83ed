"""End-to-end sensorless reconstruction of a 100-frame sweep, per stage (issue 5).

The sweep is simulated at 480x640; the models are freshly initialised ones of each preset
saved and loaded by the real checkpoint code (timing does not depend on training). Stages are
the ones `report.json` records: read, load_model, infer (preprocess + network + SE(3)
averaging), compound, segmentation (given masks posed on the grid), write.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

TITLE = "End-to-end reconstruction (100 frames, 480x640)"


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
            target = ">= 30 frames/s (probe rate)" if name == "small" else "2.58 s / 100 frames on a GPU (paper)"
            rows.append({"name": f"{name} preset: total ({frames} frames)", "value": total, "unit": "s",
                         "target": target, "note": f"{fps:.1f} frames/s, CPU, batch {batch}"})
    return rows
