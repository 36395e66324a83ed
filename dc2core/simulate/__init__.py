"""Synthetic tracked transrectal sweeps with prostate masks (training data for DC2-Net).

- :func:`simulate_sweep`: one case as a :class:`~dc2core.sweep.Sweep`.
- :func:`simulate_dataset`: many patients x sweeps, files + ``manifest.csv``.
- :class:`ProbeConfig`: imaging settings; :data:`PROBE_RANGES`: the ranges cases are drawn from.

See docs/simulator.md for the model, its measured realism and its limits.
"""
from .case import simulate_sweep
from .probe import PROBE_RANGES, ProbeConfig

__all__ = ["simulate_sweep", "simulate_dataset", "ProbeConfig", "PROBE_RANGES"]


def simulate_dataset(*args, **kwargs):
    """See :func:`dc2core.simulate.dataset.simulate_dataset`."""
    from .dataset import simulate_dataset as _run

    return _run(*args, **kwargs)
