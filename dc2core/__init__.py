"""DC2: sensorless freehand 3D ultrasound reconstruction.

Public API (imported lazily, so ``import dc2core`` stays fast)::

    dc2core.read_sweep(path, ...)      -> Sweep
    dc2core.reconstruct(sweep_or_path, options=None, *, masks="auto", out_dir=None, **overrides)
                                       -> Reconstruction (sensorless)
    dc2core.compound_sweep(sweep_or_path, options=None, ...) -> Reconstruction (tracked)
    dc2core.Options(...)               every choice of a reconstruction, one set of defaults
    dc2core.load_estimator(path=None)  a motion estimator (network or classical) behind one protocol
    dc2core.compound(sweep, poses=None, ...) -> Volume
    dc2core.Sweep, dc2core.geometry

Conventions: mm and degrees; transforms named ``a_to_b``; ITK files in LPS.
"""
from __future__ import annotations

import importlib
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

_LAZY = {
    "Sweep": ("dc2core.sweep", "Sweep"),
    "read_sweep": ("dc2core.io", "read_sweep"),
    "write_plus_metafile": ("dc2core.io", "write_plus_metafile"),
    "compound": ("dc2core.compounding", "compound"),
    "Volume": ("dc2core.compounding", "Volume"),
    "reconstruct": ("dc2core.pipeline", "reconstruct"),
    "compound_sweep": ("dc2core.pipeline", "compound_sweep"),
    "Reconstruction": ("dc2core.pipeline", "Reconstruction"),
    "Options": ("dc2core.options", "Options"),
    "load_estimator": ("dc2core.estimators", "load_estimator"),
    "evaluate_sweep": ("dc2core.evaluation", "evaluate_sweep"),
    "DC2Error": ("dc2core.errors", "DC2Error"),
    "SweepError": ("dc2core.errors", "SweepError"),
}

__all__ = sorted(_LAZY) + ["geometry", "__version__"]


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name == "geometry":
        return importlib.import_module("dc2core.geometry")
    raise AttributeError(f"module 'dc2core' has no attribute {name!r}")
