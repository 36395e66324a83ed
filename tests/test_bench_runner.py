"""benchmarks/run.py: ``--only`` re-measures some sections and keeps the others; the machine line."""
from __future__ import annotations

import os

from benchmarks.run import merge_sections

PAGE = """# Benchmarks

Written by `make bench` on 2026-01-01 00:00 UTC.

## Tracked compounding

| a | 1 |

## Simulator

| old | 13.3 |

## Prostate segmentation

| seg | 5 |
"""


def test_only_replaces_the_sections_it_ran_and_keeps_order():
    merged = merge_sections(PAGE, ["## Simulator\n\n| new | 7.6 |"])
    assert [m.split("\n", 1)[0] for m in merged] == ["## Tracked compounding", "## Simulator",
                                                      "## Prostate segmentation"]
    assert "7.6" in merged[1] and "13.3" not in "".join(merged)
    assert "| a | 1 |" in merged[0] and "| seg | 5 |" in merged[2]


def test_a_new_section_is_appended():
    merged = merge_sections(PAGE, ["## GPU\n\n| x | 1 |"])
    assert merged[-1].startswith("## GPU") and len(merged) == 4


def test_a_new_section_goes_in_module_order():
    page = ("# Benchmarks\n\n## Tracked compounding\n\n`python -m benchmarks.run --only bench_compounding`\n\n"
            "| a | 1 |\n\n## Simulator\n\n`python -m benchmarks.run --only bench_simulator`\n\n| s | 2 |\n")
    new = "## Commands\n\n`python -m benchmarks.run --only bench_command --long`\n\n| c | 3 |"
    assert [m.split("\n", 1)[0] for m in merge_sections(page, [new])] == [
        "## Commands", "## Tracked compounding", "## Simulator"]
    mid = "## Pipeline\n\n`python -m benchmarks.run --only bench_pipeline`\n\n| p | 4 |"
    assert [m.split("\n", 1)[0] for m in merge_sections(page, [mid])] == [
        "## Tracked compounding", "## Pipeline", "## Simulator"]


def test_long_and_note_reach_the_page(tmp_path, monkeypatch):
    from benchmarks import run

    class Slow:
        TITLE = "Slow"
        NOTE = ""

        @staticmethod
        def run(quick, long=False):
            Slow.NOTE = f"long was {long}"
            return [{"name": "n", "value": 1.0, "unit": "s"}]

    monkeypatch.setattr(run.pkgutil, "iter_modules", lambda paths: [type("M", (), {"name": "bench_slow"})()])
    monkeypatch.setattr(run.importlib, "import_module", lambda name: Slow)
    page = tmp_path / "b.md"
    assert run.main(["--out", str(page), "--long"]) == 0
    text = page.read_text()
    assert "`python -m benchmarks.run --only bench_slow --long`" in text and "long was True" in text
    assert run.main(["--out", str(page)]) == 0
    assert "long was False" in page.read_text()


def test_only_run_keeps_the_page_header_and_refuses_unknown_modules(tmp_path, monkeypatch, capsys):
    import pytest

    from benchmarks import run

    page = tmp_path / "b.md"
    page.write_text(PAGE)

    class Fake:
        TITLE = "Simulator"

        @staticmethod
        def run(quick):
            return [{"name": "case", "value": 7.5, "unit": "s"}]

    monkeypatch.setattr(run.pkgutil, "iter_modules", lambda paths: [type("M", (), {"name": "bench_fake"})()])
    monkeypatch.setattr(run.importlib, "import_module", lambda name: Fake)
    assert run.main(["--out", str(page), "--only", "bench_fake"]) == 0
    assert run.main(["--out", str(page), "--only", "bench_fake"]) == 0  # twice: one re-measured line
    text = page.read_text()
    assert "Written by `make bench` on 2026-01-01 00:00 UTC." in text
    assert text.count("Re-measured with `--only bench_fake`") == 1 and "| case | 7.5 | s |" in text
    assert "| a | 1 |" in text and "13.3" not in text
    with pytest.raises(SystemExit):
        run.main(["--out", str(page), "--only", "bench_nope"])
    assert "no benchmark module bench_nope" in capsys.readouterr().err


def test_machine_line_names_this_machine():
    import platform

    import torch

    from benchmarks.run import machine

    line = machine()
    assert line.startswith(f"{os.cpu_count()} CPUs (") and line.endswith(f"Python {platform.python_version()}")
    assert (", GPU " + torch.cuda.get_device_name(0) in line) if torch.cuda.is_available() else ("GPU" not in line)


def test_an_unreadable_gpu_is_said_in_the_machine_line(monkeypatch, capsys):
    import torch

    from benchmarks.run import machine

    def broken(index=0):  # what a driver / runtime mismatch gives once a device is reported
        raise RuntimeError("CUDA driver initialization failed\nmore detail")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", broken)
    line = machine()
    assert ", GPU unreadable (RuntimeError: CUDA driver initialization failed)," in line
    assert "CUDA device present but unreadable" in capsys.readouterr().err
