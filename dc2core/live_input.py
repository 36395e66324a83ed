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

Intensities (:class:`StreamScale`): the networks and the field detection want the 0..255 B-mode
scale every file reader brings frames to (:func:`dc2core.io.read.to_bmode_scale`, over the whole
sweep). A stream's range is not known in advance, so the live estimate uses one linear map fixed
by the same rule at the first IMAGE that is not uniform (a blank frame says nothing about the
range), clipped to 0..255 afterwards; the offline pass applies ``to_bmode_scale`` to the whole
received sweep, as ``dc2 reconstruct`` does to a file. 8-bit frames are passed on untouched.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DC2Error

__all__ = ["LiveInput", "FrameGeometry", "StreamScale"]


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


class StreamScale:
    """The fixed 0..255 map of a stream's frames for the live estimate (module docstring).

    8-bit frames are returned as they are. Any other frame (float32 from
    :func:`~dc2core.io.igtl.image_geometry`) is mapped by :func:`~dc2core.io.read.bmode_scale_rule`
    of the first IMAGE that is not uniform, fixed from then on: whole numbers above 255 on the full
    scale of the smallest of 10, 12, 14, 16 bits that holds that IMAGE's maximum, values within 0..1
    times 255, values within 0..255 as they are, anything else ``[min(lo, 0), hi]`` of that IMAGE
    onto 0..255. Later values outside the fixed scale are clipped to 0..255, and said once. Uniform
    IMAGEs before it are mapped by the rule of their own values.

    Attributes:
        warnings: for stderr and ``report.json`` ``warnings`` (appended as they happen; see
            :meth:`map`'s ``say``).
        info: ``report.json`` ``live.intensity`` (None while nothing but 8-bit frames arrived).
    """

    def __init__(self, image_device: str):
        self.device = image_device
        self.rule = None  # (lo, hi, offset, full, scale) once fixed; full = 255, scale = 1 for "as they are"
        self.info = None
        self.warnings: list[str] = []
        self._clip_warned = False

    def map(self, frame: np.ndarray, index: int, dtype, say=None) -> np.ndarray:
        """Frame ``index`` (H, W) of IMAGE scalar type ``dtype`` on the 0..255 scale; ``say(line)``
        is called with each new warning."""
        from .io.read import bmode_scale_rule

        if frame.dtype == np.uint8 and (self.rule is None or self.rule[2:] == (0.0, 255.0, 1.0)):
            return frame
        if self.rule is None:
            lo, hi = float(frame.min()), float(frame.max())
            rule = bmode_scale_rule(frame)
            if hi == lo:  # uniform: not a sign of the range
                return frame if rule is None else self._apply(frame, rule)
            self.rule = rule or (lo, hi, 0.0, 255.0, 1.0)
            _, _, offset, full, scale = self.rule
            self.info = {"dtype": np.dtype(dtype).newbyteorder("=").name, "fixed_at_image": index,
                         "input_range": [lo, hi], "full_scale": [offset, full], "offset": offset, "scale": scale,
                         "clipped_images": 0}
            if rule is not None:
                bits = {1023.0: " (10-bit)", 4095.0: " (12-bit)", 16383.0: " (14-bit)", 65535.0: " (16-bit)"}
                self._warn(f"the IMAGEs of '{self.device}' are {self.info['dtype']}, values {lo:.6g}..{hi:.6g} in "
                           f"IMAGE {index}: the live poses read them on the {offset:.6g}..{full:.6g} scale"
                           f"{bits.get(full, '') if offset == 0 else ''}, mapped to the 0..255 B-mode scale "
                           f"((x - {offset:.6g}) x {scale:.6g}), fixed for the stream (values outside it "
                           "clipped); the offline pass rescales the whole received sweep as dc2 reconstruct does "
                           "(report.json intensity)", say)
        _, _, offset, full, _ = self.rule
        lo, hi = float(frame.min()), float(frame.max())
        if lo < offset or hi > full:
            self.info["clipped_images"] += 1
            if not self._clip_warned:
                self._clip_warned = True
                self._warn(f"IMAGE {index} of '{self.device}' has values {lo:.6g}..{hi:.6g}, outside the "
                           f"{offset:.6g}..{full:.6g} scale fixed at IMAGE {self.info['fixed_at_image']}: clipped "
                           "to 0..255 for the live poses (said once; report.json live.intensity.clipped_images "
                           "counts them; the offline pass rescales the whole sweep)", say)
        return self._apply(frame, self.rule)

    @staticmethod
    def _apply(frame, rule):
        _, _, offset, _, scale = rule
        return np.clip((frame.astype(np.float32) - offset) * scale, 0.0, 255.0).astype(np.float32)

    def _warn(self, line: str, say) -> None:
        self.warnings.append(line)
        if say is not None:
            say(line)
