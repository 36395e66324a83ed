"""Batch export: many sweeps -> OUT/<case>/ + OUT/manifest.csv, resumable and isolated.

Each case is written by :func:`dc2core.reconstruct.reconstruct` into a staged folder that is
renamed into place only when complete, so a crash leaves either a finished case or nothing
(stale staging folders are removed on the next run). A finished case is one whose folder
holds ``report.json``. Workers are separate processes; each loads the model once.
"""
from __future__ import annotations

import csv
import os
import re
import shutil
import traceback
from pathlib import Path

from .errors import DC2Error

SWEEP_PATTERNS = (".igs.mha", ".seq.mha", ".mha", ".mhd", ".seq.nrrd", ".h5", ".mp4", ".avi")
MANIFEST_FIELDS = ["case", "input", "status", "out_dir", "volume", "segmentation", "prostate_cc",
                   "sweep_length_mm", "frames", "seconds", "error"]


def _case_name(path: Path) -> str:
    name = path.name
    for ext in SWEEP_PATTERNS:
        if name.lower().endswith(ext):
            name = name[: -len(ext)]
            break
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "case"


def list_cases(source) -> list[dict]:
    """Cases of a folder (sweep files, masks `*_mask.*` excluded) or a manifest CSV."""
    src = Path(source)
    if not src.exists():
        raise DC2Error("no such folder or manifest", path=src)
    cases = []
    if src.is_dir():
        for f in sorted(src.iterdir()):
            low = f.name.lower()
            if f.is_file() and low.endswith(SWEEP_PATTERNS) and "_mask." not in low and not low.endswith(".raw"):
                cases.append({"case": _case_name(f), "input": str(f), "masks": None})
    else:
        with open(src, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows or "path" not in rows[0]:
            raise DC2Error("a manifest needs a header with a 'path' column (and optional 'case', 'mask_path')", path=src)
        for r in rows:
            p = Path(r["path"])
            if not p.is_absolute():
                p = src.parent / p
            m = r.get("mask_path") or None
            if m and not Path(m).is_absolute():
                m = str(src.parent / m)
            cases.append({"case": r.get("case") or _case_name(p), "input": str(p), "masks": m})
    if not cases:
        raise DC2Error("holds no sweep files", path=src)
    names = [c["case"] for c in cases]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise DC2Error(f"case names are not unique: {sorted(dup)}", path=src)
    return cases


_WORKER: dict = {}


def _init_worker(threads: int, reconstruct_kwargs: dict):
    from .runtime import setup_torch

    setup_torch(threads)
    from .checkpoint import load_motion_model

    kw = dict(reconstruct_kwargs)
    kw["model"] = load_motion_model(kw.get("model"), device=kw.get("device", "cpu"))
    _WORKER["kw"] = kw


def _run_case(case: dict, out_root: str) -> dict:
    import time

    from .reconstruct import reconstruct

    t0 = time.perf_counter()
    out = Path(out_root) / case["case"]
    row = {"case": case["case"], "input": case["input"], "out_dir": str(out)}
    try:
        rec = reconstruct(case["input"], masks=case["masks"], out_dir=out, overwrite=True, **_WORKER["kw"])
        r = rec.report
        row.update(status="ok", volume=rec.files.get("volume", ""), segmentation=rec.files.get("segmentation", ""),
                   prostate_cc=r["prostate_volume_cc"] if r["prostate_volume_cc"] is not None else "",
                   sweep_length_mm=f"{r['sweep_length_mm']:.2f}", frames=r["frames"], error="")
    except DC2Error as e:
        row.update(status="failed", error=str(e))
    except Exception as e:  # noqa: BLE001 - one broken case must never stop the others
        row.update(status="failed", error=f"{type(e).__name__}: {e} | {traceback.format_exc(limit=2).strip().splitlines()[-1]}")
    row["seconds"] = f"{time.perf_counter() - t0:.2f}"
    return row


def _finished_row(case: dict, out: Path) -> dict | None:
    import json

    rep = out / "report.json"
    if not rep.is_file():
        return None
    try:
        r = json.loads(rep.read_text())
    except (OSError, ValueError):
        return None
    files = r.get("files", {})
    return {"case": case["case"], "input": case["input"], "status": "ok", "out_dir": str(out),
            "volume": files.get("volume", ""), "segmentation": files.get("segmentation", ""),
            "prostate_cc": r.get("prostate_volume_cc") or "", "sweep_length_mm": f"{r.get('sweep_length_mm', 0):.2f}",
            "frames": r.get("frames", ""), "seconds": "", "error": ""}


def run_batch(source, out_dir, *, workers: int = 1, redo: bool = False, progress_format: str = "auto",
              reconstruct_kwargs: dict | None = None) -> dict:
    """Reconstruct every case; return counts and the manifest path."""
    from .io.manifest import write_manifest
    from .progress import Progress

    cases = list_cases(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.partial-*"):
        shutil.rmtree(stale, ignore_errors=True)
    rows, todo = {}, []
    for c in cases:
        done = None if redo else _finished_row(c, out / c["case"])
        if done:
            rows[c["case"]] = done
        else:
            todo.append(c)
    skipped = len(rows)
    prog = Progress(progress_format)
    prog.stage("batch", len(todo))
    kw = reconstruct_kwargs or {}
    workers = max(1, min(workers, len(todo) or 1))
    threads = max(1, (os.cpu_count() or 1) // workers)
    if workers == 1:
        _init_worker(threads, kw)
        for i, c in enumerate(todo):
            rows[c["case"]] = _run_case(c, str(out))
            prog.update(i + 1, len(todo))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(threads, kw)) as pool:
            results = [pool.apply_async(_run_case, (c, str(out))) for c in todo]
            for i, res in enumerate(results):
                row = res.get()
                rows[row["case"]] = row
                prog.update(i + 1, len(todo))
    prog.close()
    manifest = out / "manifest.csv"
    write_manifest(manifest, MANIFEST_FIELDS, ({k: rows[c["case"]].get(k, "") for k in MANIFEST_FIELDS} for c in cases))
    failed = sum(1 for c in cases if rows[c["case"]]["status"] != "ok")
    return {"ok": len(todo) - failed, "skipped": skipped, "failed": failed, "manifest": str(manifest)}
