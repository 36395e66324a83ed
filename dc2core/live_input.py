"""The pixel geometry of a live stream (``dc2 live``): the IMAGE matrix's, or the user's.

Without options the pixel spacing is the first IMAGE matrix's (the norms of its first two
columns, :func:`dc2core.io.igtl.image_geometry`). With ``--calibration FILE`` (an Image->Probe
calibration: a PLUS device set, a .tfm/.h5/.txt transform, a 4x4 text matrix) the spacing and the
non-rigid residual are the calibration's, applied by :func:`dc2core.io.read.with_calibration`,
exactly as to an untracked sweep file (``dc2 reconstruct --calibration``); with ``--pixel-spacing
SX SY`` the spacing is that (given both, they must agree within 1 %, as everywhere). The user's
value wins over the IMAGE matrix, which is warned about when it disagrees (PLUS Server sends
``1 1 1`` when its device set puts no pixel scale into the IMAGE). Without either, a placeholder
spacing in the matrix is refused with the line every command gives
(:func:`dc2core.io.require_metric_spacing`).

Convention (4x4, mm): the IMAGE matrix is ``A_t = placement_t @ diag(mx, my, 1, 1)`` (``mx, my``:
its spacing). DC2 means pixel (row i, col j) of frame t at ``world_t @ image_affine @ (j sx, i sy,
0, 1)``. So that Slicer shows it there, the TRANSFORM sent carries ``pixel_fix = image_affine @
diag(sx / mx, sy / my, 1, 1)``: ``T_t = placement_0 @ F_t @ pixel_fix @ inv(placement_t)``
(:mod:`dc2core.live`); ``pixel_fix`` is the identity when the matrix's spacing is used.
``--reference`` is not taken: it names the world of a recording's transform chain, and a live
stream has no chain (its world is the first IMAGE's frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DC2Error

__all__ = ["LiveInput", "FrameGeometry"]


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class FrameGeometry:
    """The stream's pixel geometry, decided at its first IMAGE.

    Attributes:
        spacing: (sx, sy) mm per pixel, used for everything (the estimate, the volume, the report).
        matrix_spacing: (mx, my) mm per pixel of the first IMAGE matrix.
        source: where ``spacing`` comes from: "calibration", "spacing=" or "IMAGE matrix".
        image_affine: (4, 4) non-rigid residual of the calibration, or None (rigid, or none).
        pixel_fix: (4, 4) ``image_affine @ diag(sx / mx, sy / my, 1, 1)`` (module docstring).
        field: (H, W) bool, the ``--plus-settings`` clip rectangle / fan, or None.
        meta: Sweep meta: ``source``, ``spacing_source`` and, with a calibration, ``calibration``
            (its file and how far it is from rigid: :meth:`Calibration.summary`).
        warnings: for stderr and ``report.json`` ``warnings``.
    """

    spacing: tuple[float, float]
    matrix_spacing: tuple[float, float]
    source: str
    image_affine: np.ndarray | None
    pixel_fix: np.ndarray
    field: np.ndarray | None
    meta: dict
    warnings: list = field(default_factory=list)


@dataclass(frozen=True, eq=False)  # holds a Calibration: compared by identity
class LiveInput:
    """What ``dc2 live`` reads before it connects: a bad file stops it there, nothing written.

    Attributes:
        options: the :class:`~dc2core.options.Options` (``calibration``, ``pixel_spacing``,
            ``plus_settings`` are used here).
        calibration: the :class:`~dc2core.io.calibration.Calibration` read, or None.
    """

    options: object
    calibration: object = None

    @classmethod
    def read(cls, opts) -> "LiveInput":
        """Read ``--calibration`` and check ``--plus-settings``.

        Raises:
            FileFormatError, SweepError: a missing, unreadable or malformed file (named).
            DC2Error: ``reference`` given (a live stream has no transform chain).
        """
        if opts.reference is not None:
            raise DC2Error(f"reference={opts.reference!r} names the world frame of a PLUS recording's transform "
                           "chain; a live stream has none: its world is the first IMAGE's frame (docs/live.md)")
        cal = None
        if opts.calibration is not None:
            from .io import read_calibration

            cal = read_calibration(opts.calibration)
        if opts.plus_settings is not None:
            from .pipeline import plus_settings_config

            plus_settings_config(opts, None)
        return cls(opts, cal)

    def first_frame(self, frame: np.ndarray, matrix_spacing, *, source: str, image_device: str) -> FrameGeometry:
        """The geometry of a stream whose first IMAGE is ``frame`` (H, W) with ``matrix_spacing`` (mx, my) mm.

        Raises:
            SweepError: a placeholder matrix spacing without --pixel-spacing / --calibration (the
                line of :func:`~dc2core.io.require_metric_spacing`), or --pixel-spacing and the
                calibration disagree.
        """
        from .io.plus import SPACING_AGREEMENT, is_placeholder_spacing
        from .io.read import require_metric_spacing, with_calibration
        from .sweep import Sweep

        opts = self.options
        msp = (float(matrix_spacing[0]), float(matrix_spacing[1]))
        # float32 matrices: a rotated 1 1 1 placeholder has column norms 1 +- 1e-7
        placeholder = is_placeholder_spacing([round(v, 5) for v in msp], frame.shape[0])
        matrix = f"the IMAGE matrix of '{image_device}'"
        first = Sweep(frame[None], msp, meta={"source": source, "spacing_source": matrix})
        if self.calibration is not None:
            sweep = with_calibration(first, self.calibration, opts.pixel_spacing, source)
            kind, given, used = "calibration", f"the calibration {self.calibration.source}", "the calibration's"
        elif opts.pixel_spacing is not None:
            sweep = first.with_(spacing=opts.pixel_spacing, meta={**first.meta, "spacing_source": "spacing="})
            kind, given, used = "spacing=", "--pixel-spacing", "--pixel-spacing"
        else:
            sweep = require_metric_spacing(first.with_(meta={**first.meta, "spacing_placeholder": placeholder}))
            kind, given, used = "IMAGE matrix", None, None
        sx, sy = sweep.spacing
        warnings = []
        if given is not None and max(abs(msp[0] / sx - 1), abs(msp[1] / sy - 1)) > SPACING_AGREEMENT:
            warnings.append(f"{matrix} gives a pixel spacing of {msp[0]:.6g} x {msp[1]:.6g} mm"
                            f"{' (a placeholder)' if placeholder else ''}, {given} gives {sx:.6g} x {sy:.6g} mm: "
                            f"using {used} (the TRANSFORMs sent rescale the image to it)")
        affine = sweep.image_affine
        fix = (np.eye(4) if affine is None else affine) @ np.diag([sx / msp[0], sy / msp[1], 1.0, 1.0])
        fld = None
        if opts.plus_settings is not None:
            from .pipeline import plus_settings_config

            fld = plus_settings_config(opts, frame.shape)[1]
        meta = {k: v for k, v in sweep.meta.items() if k != "spacing_placeholder"}
        return FrameGeometry(spacing=(sx, sy), matrix_spacing=msp, source=kind, image_affine=affine, pixel_fix=fix,
                             field=fld, meta=meta, warnings=warnings)
