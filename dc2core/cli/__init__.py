"""The ``dc2`` command line.

Each command is a module in this package that defines ``NAME`` (the subcommand),
``HELP`` (one line), ``configure(parser)`` and ``run(args) -> int``. Command modules
import only argparse-level things at top level; heavy imports (torch, SimpleITK,
VTK) happen inside ``run`` so ``dc2 --help`` is instant.

A :class:`dc2core.errors.DC2Error` (bad input, existing output, corrupt model)
prints one line ``dc2: error: ...`` on stderr and exits 2, with no traceback. A bad option
value (argparse) prints one line too, ``dc2 CMD: error: argument --flag: <rule>, got <value>``,
and exits 2 before anything is read or written; the rules live in :mod:`dc2core.options`.
"""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _commands():
    mods = []
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(mod, "NAME") and hasattr(mod, "run"):
            mods.append(mod)
    return mods


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block): ``dc2 CMD: error: ...``."""

    def error(self, message):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dc2", description="DC2: sensorless freehand 3D ultrasound reconstruction.")
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"dc2 {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _commands():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.configure(p)
        p.set_defaults(_run=mod.run)
    return parser


#: The arguments that name a model file: a bundled one may be named as the docs write it, from any folder.
MODEL_ARGS = ("model", "init", "base", "segmentation_model")


def _bundled_paths(args) -> None:
    """``dc2core/weights/NAME`` (or a bundled file's bare name) given from another folder than the
    repository's root means the installed file (:func:`dc2core.checkpoint.bundled_fallback`), for
    every command alike: the leakage check, labels and provenance then read the file that runs."""
    from pathlib import Path

    for name in MODEL_ARGS:
        v = getattr(args, name, None)
        if isinstance(v, str) and v and not Path(v).exists():
            from ..checkpoint import bundled_fallback

            setattr(args, name, str(bundled_fallback(v)))


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a bad option (its one line is printed)
        return e.code if isinstance(e.code, int) else 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    _bundled_paths(args)
    from ..errors import DC2Error

    try:
        return int(args._run(args) or 0)
    except DC2Error as e:
        print(f"dc2: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dc2: interrupted", file=sys.stderr)
        return 130
    except (OSError, MemoryError) as e:
        print(f"dc2: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
