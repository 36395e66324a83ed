"""How a volume is compounded: :class:`CompoundConfig`, the one place its defaults live.

Apart from :mod:`dc2core.compounding` (whose kernels need numba) so that validating options
(:mod:`dc2core.options`, the Slicer module's runner) stays light.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["CompoundConfig", "INTERPOLATIONS", "COMPOUNDINGS"]

INTERPOLATIONS = ("nearest", "linear")
COMPOUNDINGS = ("mean", "max")


@dataclass(frozen=True)
class CompoundConfig:
    """How :func:`compound` builds a volume (the one place its defaults live).

    Attributes:
        interpolation: "nearest" (a pixel adds to the voxel containing its centre) or "linear"
            (trilinear splat into the 8 neighbouring voxels, weights the product of (1 - f, f)).
        compounding: "mean" (weighted mean of the pixels hitting a voxel) or "max".
        fill_holes_mm: fill voxels no pixel hit with the mean of hit voxels within this distance
            along each axis (a box of half-width round(fill / spacing) voxels); 0 = off. Voxels
            farther than that from every hit stay empty (0), so nothing is invented away from the
            frames. Coverage keeps the real hits only.
        max_memory_gb: refuse (ResourceError, naming a spacing that fits) when the estimated peak
            memory is larger.
        spacing_mm: voxel size used when the grid is fitted here (None: mean pixel spacing).
        oriented: fit the grid to the mean frame orientation (True) or to the world axes.
        margin_mm: margin of a fitted grid around the field pixels.
    """

    interpolation: str = "nearest"
    compounding: str = "mean"
    fill_holes_mm: float = 1.0
    max_memory_gb: float = 8.0
    spacing_mm: float | tuple[float, float, float] | None = None
    oriented: bool = True
    margin_mm: float = 1.0

    def __post_init__(self) -> None:
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {self.interpolation!r}")
        if self.compounding not in COMPOUNDINGS:
            raise ValueError(f"compounding must be one of {COMPOUNDINGS}, got {self.compounding!r}")
        if not (math.isfinite(self.fill_holes_mm) and 0 <= self.fill_holes_mm <= 10):
            raise ValueError(f"fill_holes_mm must be in [0, 10] mm (small gaps only), got {self.fill_holes_mm!r}")
        if not (math.isfinite(self.max_memory_gb) and self.max_memory_gb > 0):
            raise ValueError(f"max_memory_gb must be > 0, got {self.max_memory_gb!r}")
