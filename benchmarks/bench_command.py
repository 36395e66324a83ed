"""The commands as a user runs them: ``dc2 reconstruct`` and ``dc2 compound`` in a fresh process.

Each measurement starts ``python -m dc2core reconstruct|compound SWEEP --out NEW_FOLDER`` as a
child process on a simulated 480 x 640 sweep with its fan and no masks (so the segmentation
network runs), default options, every output written, and times it from the start of the
process to its exit: interpreter start, imports, model loads, the work and the writing. The
per-stage figures come from the run's own report.json (``timings_s``); "start-up" is the wall
time before the report's clock starts and after it stops (interpreter, imports, the CLI).

- first run after install: an empty numba cache (``NUMBA_CACHE_DIR`` pointed at a new folder),
  so the compiled kernels are built; Python's bytecode caches are written as a user's Python
  writes them (``PYTHONDONTWRITEBYTECODE`` is dropped for the child), the OS file cache is warm;
- second run: the same cache, the state every later run is in (median of 3).

Peak memory is the child's own ``ru_maxrss`` (``os.wait4``). ``--long`` (``python -m
benchmarks.run --only bench_command --long``) adds a 2,000-frame sweep (614 MB of frames).

Simulated inputs are kept in ``benchmark-work/command-inputs`` (keyed by the simulator's source),
as simulating 2,000 frames takes minutes.
"""
from __future__ import annotations

import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TITLE = "The commands as a user runs them (fresh process, 480x640 frames)"
ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "benchmark-work" / "command-inputs"
REPEATS = 3
#: set by run(): a paragraph for the page (load average, other jobs)
NOTE = ""
STAGES = ("read", "load_model", "motion", "compound", "segmentation", "evaluate", "write")


def simulated_input(frames: int, seed: int) -> Path:
    """A simulated sweep (fan, tracked, no masks) as a PLUS metafile, cached per simulator source."""
    src = hashlib.sha1()
    for f in sorted((ROOT / "dc2core" / "simulate").glob("*.py")):
        src.update(f.read_bytes())
    path = CACHE / f"sim{seed}-{frames}x480x640-{src.hexdigest()[:10]}.igs.mha"
    if not path.is_file():  # in a child: this process stays small (see run_command)
        print(f"[bench] simulating {frames} frames of 480x640 (seed {seed}) ...", file=sys.stderr, flush=True)
        CACHE.mkdir(parents=True, exist_ok=True)
        code = ("import sys; from dc2core.io import write_plus_metafile; from dc2core.simulate import simulate_sweep; "
                f"s = simulate_sweep({seed}, n_frames={frames}, height=480, width=640); "
                "write_plus_metafile(s.with_(masks=None), sys.argv[1], overwrite=True)")
        subprocess.run([sys.executable, "-c", code, str(path)], cwd=ROOT, env=_child_env(CACHE / "numba"), check=True)
    return path


def run_command(args: list[str], env: dict) -> dict:
    """Run ``python -m dc2core ARGS`` as a child; wall time (s), peak RSS (bytes), its report.

    The child's ``ru_maxrss`` also counts the memory of this process at the fork (Linux carries
    the parent's high-water mark across the exec), so this process never loads a sweep: the
    inputs are simulated in children too, and the figure is the command's own peak (plus the
    few tens of MB of this process)."""
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "dc2core", *args], cwd=ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage (peak RSS)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"dc2 {' '.join(args)} failed ({proc.returncode}): {err.read().decode()[-2000:]}")
    report = json.loads((Path(args[args.index("--out") + 1]) / "report.json").read_text())
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss": usage.ru_maxrss * 1024, "report": report}


def _child_env(numba_cache: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["NUMBA_CACHE_DIR"] = str(numba_cache)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # a user's Python keeps its bytecode caches
    return env


def _load() -> float:
    return os.getloadavg()[0]


def measure(command: str, src: Path, tmp: Path, *, repeats: int = REPEATS, extra=(), tag: str = "") -> dict:
    """First run (empty numba cache) and ``repeats`` second runs of ``dc2 COMMAND SRC [EXTRA]``."""
    cache = tmp / f"numba-{command}{tag}"
    env = _child_env(cache)
    loads = [_load()]
    first = run_command([command, str(src), "--out", str(tmp / f"{command}{tag}-first"), *extra], env)
    warm = []
    for k in range(repeats):
        loads.append(_load())
        warm.append(run_command([command, str(src), "--out", str(tmp / f"{command}{tag}-warm{k}"), *extra], env))
    median = sorted(warm, key=lambda r: r["wall"])[len(warm) // 2]
    return {"first": first, "warm": warm, "median": median, "load": statistics.mean(loads)}


def _isal() -> bool:
    try:
        import isal  # noqa: F401
    except ImportError:
        return False
    return True


def _rows(label: str, m: dict, frames: int, target: str) -> list[dict]:
    med, first = m["median"], m["first"]
    t = med["report"]["timings_s"]
    runs = ", ".join(f"{r['wall']:.2f}" for r in m["warm"])
    rows = [{"name": f"{label}: second run (median of {len(m['warm'])})", "value": med["wall"], "unit": "s",
             "target": target, "note": f"runs {runs} s; {frames / med['wall']:.1f} frames/s; {med['cpu']:.2f} "
                                       f"CPU-s (user + system, all threads); load average {m['load']:.1f}"},
            {"name": f"{label}: first run after install", "value": first["wall"], "unit": "s", "target": "",
             "note": "empty numba cache: the compounding kernels are compiled (once per install); "
                     f"{first['cpu']:.1f} CPU-s"}]
    startup = med["wall"] - t["total"]
    rows.append({"name": f"{label}: start-up (interpreter, imports, CLI)", "value": startup, "unit": "s",
                 "target": "", "note": "wall time outside the report's clock"})
    for stage in STAGES:
        if stage in t:
            rows.append({"name": f"{label}: {stage}", "value": t[stage], "unit": "s", "target": "",
                         "note": "report.json timings_s of the median run"})
    if "segmentation_network_during_compound" in t:
        rows.append({"name": f"{label}: segmentation network (beside the compounding)",
                     "value": t["segmentation_network_during_compound"], "unit": "s", "target": "",
                     "note": "its own time, overlapped with the compound stage (not added to the total)"})
    rows.append({"name": f"{label}: peak memory", "value": med["rss"] / 2 ** 30, "unit": "GiB", "target": "",
                 "note": "ru_maxrss of the child"})
    return rows


def run(quick: bool, long: bool = False) -> list[dict]:
    global NOTE
    frames_r, frames_c = (30, 60) if quick else (100, 300)
    rows = []
    with tempfile.TemporaryDirectory(prefix="dc2-bench-command-") as tmp:
        tmp = Path(tmp)
        src_r = simulated_input(frames_r, 11)
        src_c = simulated_input(frames_c, 13)
        rec = measure("reconstruct", src_r, tmp)
        rows += _rows(f"dc2 reconstruct, {frames_r} frames", rec, frames_r,
                      f"<= {frames_r / 30:.1f} s (acquired at 30 frames/s)")
        spk = measure("reconstruct", src_r, tmp, extra=["--model", str(ROOT / "dc2core" / "weights" / "speckle_net.json")],
                      tag="-speckle")
        rows += _rows(f"dc2 reconstruct --model dc2core/weights/speckle_net.json, {frames_r} frames", spk, frames_r,
                      f"<= {frames_r / 30:.1f} s (acquired at 30 frames/s)")
        comp = measure("compound", src_c, tmp)
        rows += _rows(f"dc2 compound, {frames_c} frames", comp, frames_c, f"<= {frames_c / 30:.0f} s")
        loads = [rec["load"], spk["load"], comp["load"]]
        if long:
            big = simulated_input(200 if quick else 2000, 12)
            loads.append(_load())
            r = run_command(["reconstruct", str(big), "--out", str(tmp / "long")], _child_env(tmp / "numba-reconstruct"))
            n = r["report"]["frames"]
            rows.append({"name": f"dc2 reconstruct, {n} frames: peak memory", "value": r["rss"] / 2 ** 30,
                         "unit": "GiB", "target": "<= 8", "note": f"{n} x 480 x 640 uint8 frames = "
                         f"{n * 480 * 640 / 1e6:.0f} MB; grid {'x'.join(map(str, r['report']['volume']['size']))}"})
            rows.append({"name": f"dc2 reconstruct, {n} frames: wall time", "value": r["wall"], "unit": "s",
                         "target": f"<= {n / 30:.0f} s", "note": f"load average {loads[-1]:.1f}"})
    load = max(loads)
    NOTE = (f"Python {sys.version.split()[0]}; gzip by {'ISA-L (isal)' if _isal() else 'zlib (isal not installed)'}. "
            f"Load average (1 min) before the runs: {', '.join(f'{x:.1f}' for x in loads)}"
            + (" -- other jobs were running on this machine, so these wall times are high." if load > 0.7 else "."))
    if not long:
        NOTE += " The 2,000-frame row needs `--long`."
    return rows
