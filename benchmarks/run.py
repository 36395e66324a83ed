"""`make bench`: run every benchmarks/bench_*.py and write docs/benchmarks.md.

Each module defines ``TITLE`` and ``run(quick: bool) -> list[dict]``, each row a dict with
``name``, ``value``, ``unit`` and optionally ``target`` and ``note``; a module whose ``run``
takes ``long`` gets ``long=True`` with ``--long`` (its slow rows), and a module's ``NOTE``
(set by its ``run``) is printed under its section's command line. Rows are measured on the
machine that runs this; the page records which machine that was. Sections come in the order
of the module names (``bench_command``, the commands as a user runs them, first).
"""
from __future__ import annotations

import argparse
import datetime
import importlib
import inspect
import os
import re
import pkgutil
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def best_time(fn, repeat: int) -> float:
    """Wall seconds of the fastest of ``repeat`` calls of ``fn``, after one warm-up call (imports,
    sessions, caches, the first pass)."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(open("/proc/meminfo").readline().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    return f"{os.cpu_count()} CPUs ({cpu}){mem}{gpu_name()}, Python {platform.python_version()}"


def gpu_name() -> str:
    """``", GPU <name>"`` for the first CUDA device, ``""`` when torch sees none.

    A device that torch reports but cannot open (a driver / CUDA runtime mismatch raises
    ``RuntimeError``, of which ``torch.AcceleratorError`` is one) is named as unreadable in the
    machine line and on stderr, so a page measured without its GPU says so.
    """
    import torch  # a dependency of dc2core; imported here so that --help stays quick

    try:
        if not torch.cuda.is_available():
            return ""
        return ", GPU " + torch.cuda.get_device_name(0)
    except RuntimeError as e:
        why = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'no message'}"
        print(f"[bench] CUDA device present but unreadable ({why})", file=sys.stderr)
        return f", GPU unreadable ({why})"


def merge_sections(old_page: str, new_sections: list[str]) -> list[str]:
    """The sections of ``old_page`` (split at ``## `` headings) with those re-measured replaced.

    ``--only`` reruns a few modules; the others' published figures stay as they were, in
    their order, and a section that is new is appended.
    """
    def title(sec: str) -> str:
        return sec.split("\n", 1)[0]

    old = ["## " + part.strip("\n") for part in old_page.split("\n## ")[1:]]
    fresh = {title(s): s for s in new_sections}
    merged = [fresh.pop(title(s), s) for s in old]
    for sec in [s for s in new_sections if title(s) in fresh]:  # a new section: in module order
        name = module_of(sec)
        at = next((i for i, m in enumerate(merged) if name and module_of(m) and module_of(m) > name), len(merged))
        merged.insert(at, sec)
    return merged


def module_of(section: str) -> str | None:
    """The module a section was measured by (from its ``--only NAME`` line), or None."""
    m = re.search(r"--only (bench_\w+)", section)
    return m.group(1) if m else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="docs/benchmarks.md")
    ap.add_argument("--only", nargs="*", help="module names (e.g. bench_compounding)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run, not for the docs)")
    ap.add_argument("--long", action="store_true", help="also the slow rows of modules that have them "
                                                        "(bench_command: a 2,000-frame sweep)")
    args = ap.parse_args(argv)
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            ap.error(f"no benchmark module {', '.join(unknown)}; known: {', '.join(names)}")
        names = [n for n in names if n in args.only]
    sections = []
    for name in names:
        mod = importlib.import_module(f"benchmarks.{name}")
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        kw = {"long": True} if args.long and "long" in inspect.signature(mod.run).parameters else {}
        rows = mod.run(quick=args.quick, **kw)
        dt = time.perf_counter() - t0
        when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        cmd = f"python -m benchmarks.run --only {name}" + (" --long" if kw else "")
        lines = [f"## {mod.TITLE}", "", f"`{cmd}` ({dt:.0f} s, {when})", ""]
        if getattr(mod, "NOTE", ""):
            lines += [mod.NOTE, ""]
        lines += ["| measurement | value | unit | target | note |", "|---|---|---|---|---|"]
        for r in rows:
            v = r["value"]
            vs = f"{v:.4g}" if isinstance(v, float) else str(v)
            lines.append(f"| {r['name']} | {vs} | {r.get('unit', '')} | {r.get('target', '')} | {r.get('note', '')} |")
            print(f"  {r['name']}: {vs} {r.get('unit', '')}", file=sys.stderr)
        sections.append("\n".join(lines))
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = ["# Benchmarks", "", f"Written by `make bench` on {stamp}.", "", f"Machine: {machine()}.", "",
            "Every figure below comes from the command shown with it; rerun it to check.", ""]
    if args.quick:
        head.insert(2, "**Quick (smoke) run: smaller sizes, not the published figures.**\n")
    out = Path(args.out)
    if args.only and not args.quick and out.exists():
        old_page = out.read_text()
        if "Quick (smoke) run" not in old_page:  # a smoke page is replaced, never merged into
            sections = merge_sections(old_page, sections)
            old_head = old_page.split("\n## ", 1)[0].rstrip("\n").split("\n")
            head = [line for line in old_head if not line.startswith("Re-measured with `--only ")]
            head += [f"Re-measured with `--only {' '.join(names)}` on {stamp}, on {machine()} "
                     "(each section's line gives its date).", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head) + "\n" + "\n\n".join(sections) + "\n")
    print(f"[bench] wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
