"""One options object for a reconstruction, and the constants every front end shares.

:class:`Options` holds every choice of a reconstruction (input pixel spacing and calibration,
motion estimator, compounding, segmentation, output). ``dc2core.reconstruct``,
``dc2core.compound_sweep``, ``dc2core.live.run_live``, the CLI flags of ``dc2 reconstruct`` /
``dc2 batch`` / ``dc2 compound`` / ``dc2 live`` (:func:`add_arguments`, :func:`from_args`) and the
Slicer module's choices are
derived from it, so there is one set of defaults and one rule per value. Compounding's own
defaults stay in :class:`dc2core.compounding.CompoundConfig` (which this module imports, and
which imports nothing heavy).

Naming: ``pixel_spacing`` is the input frames' (sx, sy) mm per pixel; ``voxel_mm`` is the
output grid's voxel size (``CompoundConfig.spacing_mm``).

This module imports nothing heavy (no numpy at import, no torch), so ``dc2 --help`` stays fast.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable

from .errors import DC2Error

#: Output image formats (volume and segmentation).
FORMATS = ("nii.gz", "nii", "nrrd", "mha")
#: World frame of a sensorless result: frame 0's image frame, or the input's first tracked pose.
ANCHORS = ("frame0", "first-pose")
#: Devices a network may run on ("auto": CUDA when torch sees one, else CPU; "cuda:N" also accepted).
DEVICES = ("auto", "cpu", "cuda", "mps")
#: Where the segmentation comes from: given masks else the network ("auto"), only given masks,
#: always the network, or none.
SEGMENTATION_MODES = ("auto", "given", "predict", "none")
#: Splat kernel and compounding rule of the volume (CompoundConfig checks the same tuples).
INTERPOLATIONS = ("nearest", "linear")
COMPOUNDINGS = ("mean", "max")


# -- rules: each returns the value or raises ValueError("<rule>, got <value>") -------------------

def _int_at_least(v, lo: int) -> int:
    try:
        i = int(str(v), 10) if isinstance(v, str) else int(v)
    except (TypeError, ValueError):
        raise ValueError(f"must be an integer >= {lo}, got {v!r}") from None
    if isinstance(v, float) and v != i or i < lo:
        raise ValueError(f"must be an integer >= {lo}, got {v!r}")
    return i


def _float_above(v, *, zero_ok: bool) -> float:
    rule = ">= 0" if zero_ok else "> 0"
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"must be a number {rule}, got {v!r}") from None
    if not (math.isfinite(f) and (f >= 0 if zero_ok else f > 0)):
        raise ValueError(f"must be a finite number {rule}, got {v!r}")
    return f


def positive_int(v) -> int:
    return _int_at_least(v, 1)


def nonnegative_int(v) -> int:
    return _int_at_least(v, 0)


def positive_float(v) -> float:
    return _float_above(v, zero_ok=False)


def nonnegative_float(v) -> float:
    return _float_above(v, zero_ok=True)


def positive_float_pair(v) -> tuple[float, float]:
    """``"A,B"`` (or a pair) -> two finite numbers > 0."""
    parts = v.split(",") if isinstance(v, str) else v
    try:
        a, b = (float(x) for x in parts)
    except (TypeError, ValueError):
        raise ValueError(f"must be two numbers > 0 as A,B, got {v!r}") from None
    if not all(math.isfinite(x) and x > 0 for x in (a, b)):
        raise ValueError(f"must be two finite numbers > 0 as A,B, got {v!r}")
    return a, b


def device_name(v) -> str:
    s = str(v)
    head, _, idx = s.partition(":")
    if head not in DEVICES or (idx and not (head == "cuda" and idx.isdigit())):
        raise ValueError(f"must be one of {', '.join(DEVICES)} or cuda:N, got {v!r}")
    return s


def boolean(v) -> bool:
    """True or False (also 0 / 1, and NumPy's booleans); a string such as ``"no"`` is refused rather
    than read as True, as Python would (a value from a config file or a CSV cell)."""
    if isinstance(v, bool) or (getattr(v, "dtype", None) is not None and v.dtype.kind == "b" and v.ndim == 0):
        return bool(v)
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    raise ValueError(f"must be True or False, got {v!r}")


def one_of(choices: tuple[str, ...]) -> Callable[[Any], str]:
    def check(v) -> str:
        if v not in choices:
            raise ValueError(f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    check.__name__ = "choice"
    return check


_ARGPARSE_TYPES: dict = {}


def argparse_type(rule: Callable[[Any], Any]):
    """The argparse ``type=`` of a rule (one object per rule): its ValueError text becomes
    argparse's one-line error."""
    if rule in _ARGPARSE_TYPES:
        return _ARGPARSE_TYPES[rule]

    def parse(text):
        try:
            return rule(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = getattr(rule, "__name__", "value")
    _ARGPARSE_TYPES[rule] = parse
    return parse


#: argparse types of the common rules, for the commands' own numeric flags.
POS_INT = argparse_type(positive_int)
NONNEG_INT = argparse_type(nonnegative_int)
POS_FLOAT = argparse_type(positive_float)
NONNEG_FLOAT = argparse_type(nonnegative_float)
POS_FLOAT_PAIR = argparse_type(positive_float_pair)


def _opt(default, flag: str | None, help: str, rule=None, **cli) -> Any:
    """A dataclass field with its CLI flag, help text and validation rule."""
    return field(default=default, metadata={"flag": flag, "help": help, "rule": rule, "cli": cli})


@dataclass(frozen=True)
class Options:
    """Every choice of a reconstruction; the defaults are the product's defaults.

    Attributes (CLI flag in brackets):
        pixel_spacing: (sx, sy) mm per pixel for inputs that do not carry it [--pixel-spacing].
        calibration: an Image->Probe calibration file (PLUS device set, .tfm/.h5/.txt, 4x4 text)
            [--calibration]; reference: the PLUS coordinate frame of the world [--reference].
        transforms: a Slicer ``.seq.nrrd``'s transform sequence [--transforms] (per sweep: not a
            ``dc2 batch`` flag but its manifest's ``transforms_path`` column).
        scene_image: a saved Slicer scene's (``.mrb`` / ``.mrml``) image sequence, where it holds
            several [--scene-image] (per sweep, like ``transforms``).
        plus_settings: a PLUS device set whose VolumeReconstruction element sets the volume's
            spacing, clip rectangle / fan, interpolation and compounding [--plus-settings].
        model: motion estimator: None (the bundled DC2-Net), a ``.safetensors`` network, a fitted
            ``.json`` classical estimator, or a loaded estimator object [--model].
        anchor: world frame, one of :data:`ANCHORS` [--anchor].
        sweep_angle_deg: the sweep's whole rotation from its first to its last frame, known from
            outside the images (a stepper's dial, an orientation sensor's first and last
            readings); the estimated tilt is scaled to it (:func:`dc2core.geometry.scale_tilt_to_angle`)
            [--sweep-angle].
        orientation_sensor: the name of an orientation sensor's per-frame transform in a PLUS
            recording (``OrientationSensorToTracker``: an IMU on the probe); the angle between its
            first and last frame's readings is the sweep angle [--orientation-sensor].
        stride: sliding-window stride of a network, frames [--stride].
        batch_size: windows per network batch [--batch-size].
        device: one of :data:`DEVICES` or "cuda:N" [--device].
        voxel_mm: isotropic output voxel size, mm; None = mean pixel spacing [--voxel-size].
        interpolation, compounding, fill_holes_mm, max_memory_gb, oriented: the volume's
            :class:`~dc2core.compounding.CompoundConfig` [--interpolation, --compounding,
            --fill-holes-mm, --max-memory-gb, --axis-aligned]; None = its default.
        segmentation: one of :data:`SEGMENTATION_MODES` [--no-segmentation gives "none"].
        segmentation_model: segmentation checkpoint; None = bundled [--segmentation-model].
        segmentation_zoom: the segmentation network's zoomed second pass on frames coarser than its
            training frames (docs/segmentation.md, "Zoom to the gland") [--no-segmentation-zoom
            gives False].
        segmentation_mirror: average the segmentation network's output on each frame with its
            output on the mirrored frame (docs/segmentation.md, "Mirrored and averaged")
            [--no-segmentation-mirror gives False: one network pass per frame, faster].
        fmt: output image format, one of :data:`FORMATS` [--format].
        overwrite: replace an existing output folder [--overwrite].
        evaluate: with tracking in the input, put the paper's metrics in the report.
    """

    pixel_spacing: tuple[float, float] | None = _opt(
        None, "--pixel-spacing", "pixel spacing in mm (SX SY), for inputs that do not carry it (video, PNG)",
        positive_float, nargs=2, metavar=("SX", "SY"))
    calibration: str | None = _opt(
        None, "--calibration", "Image->Probe calibration: a PLUS device-set XML, a Slicer/ITK transform "
                               "(.tfm, .h5, .txt) or a 4x4 text matrix (applied as PLUS does, full affine)",
        metavar="FILE")
    reference: str | None = _opt(
        None, "--reference", "PLUS recordings: the coordinate frame the volume is in (default Reference, "
                             "else Tracker)", metavar="NAME")
    transforms: str | None = _opt(
        None, "--transforms", "Slicer .seq.nrrd input: its transform sequence (.seq.mha, e.g. Slicer's "
                              "ImageToReference-Sequence.seq.mha; default NAME_transforms.seq.mha beside it, else "
                              "the folder's only .seq.mha when it has as many items)", metavar="FILE")
    scene_image: str | None = _opt(
        None, "--scene-image", "Slicer scene input (.mrb / .mrml) with several image sequences: the one to read "
                               "(its sequence node's name, e.g. Image_Reference-Sequence)", metavar="NAME")
    plus_settings: str | None = _opt(
        None, "--plus-settings", "a PLUS device-set XML whose VolumeReconstruction element gives the output "
                                 "spacing, clip rectangle, fan, interpolation and compounding (flags given "
                                 "here win)", metavar="FILE")
    model: Any = _opt(None, "--model", "motion estimator: a .safetensors network or a .json estimator (default: "
                                       "the bundled DC2-Net out-of-plane with registration in-plane, "
                                       "dc2core/weights/dc2net_small_registered.json)")
    anchor: str = _opt("frame0", "--anchor", "world frame: frame 0's image frame, or the input's first tracked pose",
                       one_of(ANCHORS), choices=ANCHORS)
    sweep_angle_deg: float | None = _opt(
        None, "--sweep-angle", "the sweep's whole rotation, first to last frame, in degrees, known from outside the "
                               "images (a stepper's dial, an orientation sensor): the estimated tilt is scaled to it",
        nonnegative_float, metavar="DEG")
    orientation_sensor: str | None = _opt(
        None, "--orientation-sensor", "PLUS recording with an orientation sensor (an IMU) on the probe: the name of its "
                                      "per-frame transform (e.g. OrientationSensorToTracker); the angle it turned "
                                      "from the first to the last frame is the sweep angle (as --sweep-angle)",
        metavar="NAME")
    stride: int = _opt(1, "--stride", "sliding-window stride of a network, frames (default 1)", positive_int)
    batch_size: int = _opt(16, "--batch-size", "windows per network batch (default 16)", positive_int)
    device: str = _opt("auto", "--device", "auto (CUDA if available), cpu, cuda, cuda:N or mps", device_name)
    voxel_mm: float | None = _opt(None, "--voxel-size", "output voxel size, mm (default: mean pixel spacing)",
                                  positive_float, metavar="MM")
    interpolation: str | None = _opt(None, "--interpolation", "splat kernel (default: nearest)",
                                     one_of(INTERPOLATIONS), choices=INTERPOLATIONS)
    compounding: str | None = _opt(None, "--compounding", "how overlapping pixels combine (default: mean)",
                                   one_of(COMPOUNDINGS), choices=COMPOUNDINGS)
    fill_holes_mm: float | None = _opt(None, "--fill-holes-mm", "fill empty voxels from hits within this distance, "
                                       "mm (default 1; 0 = off)", nonnegative_float, metavar="MM")
    max_memory_gb: float | None = _opt(None, "--max-memory-gb", "refuse grids needing more memory (default 8)",
                                       positive_float, metavar="GB")
    oriented: bool = _opt(True, None, "grid aligned with the mean frame orientation (else the world axes)", boolean)
    segmentation: str = _opt("auto", None, "segmentation source", one_of(SEGMENTATION_MODES))
    segmentation_model: str | None = _opt(None, "--segmentation-model",
                                          "segmentation checkpoint (default: the bundled network)")
    segmentation_zoom: bool = _opt(True, None, "the segmentation network's zoomed pass on frames coarser than "
                                               "its training frames", boolean)
    segmentation_mirror: bool = _opt(True, None, "the segmentation network's output averaged with its output on "
                                                 "the mirrored frames", boolean)
    fmt: str = _opt("nii.gz", "--format", "image format of the written volume and segmentation",
                    one_of(FORMATS), choices=FORMATS)
    overwrite: bool = _opt(False, None, "replace an existing output folder", boolean)
    evaluate: bool = _opt(True, None, "with tracking in the input, put the paper's metrics in the report", boolean)

    def __post_init__(self) -> None:
        for f in fields(self):
            rule, v = f.metadata.get("rule"), getattr(self, f.name)
            if rule is boolean and v is None:  # None: the default, as for every other option
                object.__setattr__(self, f.name, f.default)
                continue
            if rule is None or v is None:
                continue
            try:
                checked = tuple(rule(x) for x in v) if f.metadata["cli"].get("nargs") else rule(v)
            except (TypeError, ValueError) as e:
                raise DC2Error(f"{f.name} {e}") from None
            if f.metadata["cli"].get("nargs") and len(checked) != f.metadata["cli"]["nargs"]:
                raise DC2Error(f"{f.name} must hold {f.metadata['cli']['nargs']} values, got {v!r}")
            object.__setattr__(self, f.name, checked)
        try:
            self.compound_config()
        except ValueError as e:
            raise DC2Error(str(e)) from None

    def compound_config(self, base: dict | None = None):
        """The volume's :class:`~dc2core.compounding.CompoundConfig`: options given here win over
        ``base`` (e.g. a PLUS device set's settings), which wins over CompoundConfig's defaults."""
        from .compound_config import CompoundConfig  # light: no numba

        given = {"interpolation": self.interpolation, "compounding": self.compounding,
                 "fill_holes_mm": self.fill_holes_mm, "max_memory_gb": self.max_memory_gb,
                 "spacing_mm": self.voxel_mm, "oriented": None if self.oriented else False}
        return CompoundConfig(**{**(base or {}), **{k: v for k, v in given.items() if v is not None}})

    def with_(self, **changes) -> "Options":
        """A copy with some options changed (validated again)."""
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise DC2Error(f"unknown option(s) {', '.join(unknown)}; options: "
                           f"{', '.join(f.name for f in fields(self))}")
        return replace(self, **changes)


#: Option groups of each command (the flags :func:`add_arguments` adds).
INPUT = ("pixel_spacing", "calibration", "reference")
#: `dc2 live`'s: no reference (it names the world of a recording's transform chain; a stream has none).
LIVE_INPUT = ("pixel_spacing", "calibration")
#: One sweep's own files: `dc2 reconstruct` and `dc2 compound` (`dc2 batch` takes them per row of its manifest).
SWEEP_FILES = ("transforms", "scene_image")
PLUS = ("plus_settings",)
MOTION = ("model", "anchor", "sweep_angle_deg", "orientation_sensor", "stride", "batch_size", "device")
VOLUME = ("voxel_mm", "interpolation", "compounding", "fill_holes_mm", "max_memory_gb")
SEGMENTATION = ("segmentation_model",)
OUTPUT = ("fmt",)


def add_arguments(parser: argparse.ArgumentParser, names) -> None:
    """Add the CLI flags of the named :class:`Options` fields (defaults: None = Options' default)."""
    meta = {f.name: f for f in fields(Options)}
    for name in names:
        f = meta[name]
        md = f.metadata
        kw = dict(md["cli"])
        if md["rule"] is not None and "choices" not in kw:
            kw["type"] = argparse_type(md["rule"])
        default = f.default
        shown = "" if default is None or "(default" in md["help"] else f" (default {default})"
        parser.add_argument(md["flag"], dest=name, default=None, help=md["help"] + shown, **kw)


def add_common_flags(parser: argparse.ArgumentParser, *, overwrite: bool = True) -> None:
    """--no-segmentation, --axis-aligned and (``overwrite``) --overwrite: the boolean options."""
    parser.add_argument("--no-segmentation", action="store_true", help="do not produce a segmentation")
    parser.add_argument("--no-segmentation-zoom", action="store_true",
                        help="the segmentation network on the whole frame only, without its zoomed pass on "
                             "frames coarser than its training frames (docs/segmentation.md)")
    parser.add_argument("--no-segmentation-mirror", action="store_true",
                        help="one segmentation network pass per frame, without averaging in its pass on the "
                             "mirrored frame (faster; docs/segmentation.md)")
    parser.add_argument("--axis-aligned", action="store_true",
                        help="grid along the world axes (default: aligned with the mean frame orientation)")
    if overwrite:
        parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def from_args(args: argparse.Namespace, **fixed) -> Options:
    """The :class:`Options` of parsed arguments: flags not given keep the defaults."""
    kw = {}
    for f in fields(Options):
        v = getattr(args, f.name, None)
        if v is not None and f.metadata.get("flag"):
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    if getattr(args, "no_segmentation", False):
        kw["segmentation"] = "none"
    if getattr(args, "no_segmentation_zoom", False):
        kw["segmentation_zoom"] = False
    if getattr(args, "no_segmentation_mirror", False):
        kw["segmentation_mirror"] = False
    if getattr(args, "axis_aligned", False):
        kw["oriented"] = False
    if getattr(args, "overwrite", False):
        kw["overwrite"] = True
    kw.update(fixed)
    return Options(**kw)
