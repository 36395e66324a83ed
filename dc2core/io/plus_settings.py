"""A PLUS device set's ``<VolumeReconstruction>`` settings, and the imaging field they define.

:func:`read_plus_settings` returns the element's attributes as plain values (units in the key
names, PLUS's defaults where an attribute is absent, the deprecated spellings understood as PLUS
understands them). :func:`plus_imaging_field` turns the clip rectangle and the fan into the (H, W)
bool field of pixels PLUS pastes, with PLUS's exact rules (vtkIGSIOPasteSliceIntoVolume):

- clip rectangle (pixels, MF image): columns ``ceil(ox) .. floor(ox + w)`` and rows
  ``ceil(oy) .. floor(oy + h)``, both ends included, clipped to the frame; size ``0 0`` = the
  whole frame;
- fan (applied with the rectangle, only when the two angles are not both 0): with
  ``x = col - fan_origin_x`` and ``y = row - fan_origin_y`` (pixels; PLUS's frames have unit
  spacing), a pixel is kept when ``y >= 0``, ``tan(a_min) <= x / y <= tan(a_max)`` (angles from
  the depth axis, positive toward increasing columns; the two angles may come in either order)
  and ``r_start <= sqrt(x^2 + y^2) <= r_stop``. The fan origin pixel itself (0 / 0) is kept.

The settings are in the MF orientation, the one DC2's frames are in.
``OutputOrigin`` / ``OutputExtent`` are reported, but PLUS's VolumeReconstructor application
always fits the volume to the frames (``SetOutputExtentFromFrameList``), and so does DC2.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .calibration import MAX_CALIBRATION_BYTES

__all__ = ["read_plus_settings", "plus_imaging_field"]

_INTERPOLATION = {"NEAREST_NEIGHBOR": "nearest", "LINEAR": "linear"}
_COMPOUNDING = {"MEAN": "mean", "MAXIMUM": "max", "LATEST": "latest", "IMPORTANCE_MASK": "importance_mask"}


def _element(path: Path):
    import xml.etree.ElementTree as ET

    if not path.is_file():
        raise FileFormatError("PLUS device-set file not found" if not path.exists() else "is not a file", path=path)
    if path.stat().st_size > MAX_CALIBRATION_BYTES:
        raise FileFormatError("file is too large for a PLUS device set", path=path)
    try:
        root = ET.fromstring(path.read_bytes())
    except ET.ParseError as e:
        raise FileFormatError(f"not a valid XML device set ({e})", path=path) from e
    direct = [el for el in root if el.tag == "VolumeReconstruction"]
    found = direct or list(root.iter("VolumeReconstruction"))
    if len(found) != 1:
        raise FileFormatError(f"{'no' if not found else len(found)} <VolumeReconstruction> element"
                              f"{'' if not found else 's'} in the device set; expected one", path=path)
    return found[0]


def _vector(el, name: str, n: int, path, *, cast=float):
    text = el.get(name)
    if text is None:
        return None
    parts = text.replace(",", " ").split()
    try:
        vals = [cast(float(v)) if cast is int else cast(v) for v in parts]
    except ValueError as e:
        raise FileFormatError(f"VolumeReconstruction {name}={text!r} is not {n} numbers", path=path) from e
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise FileFormatError(f"VolumeReconstruction {name}={text!r} has {len(vals)} values, expected {n} finite ones",
                              path=path)
    return vals


def _choice(el, name: str, table: dict, path, default=None):
    text = el.get(name)
    if text is None:
        return default
    key = text.strip().upper()
    if key not in table:
        raise FileFormatError(f"VolumeReconstruction {name}={text!r}; PLUS accepts {', '.join(table)}", path=path)
    return table[key]


def read_plus_settings(path) -> dict:
    """The ``<VolumeReconstruction>`` element of a PLUS device set, as plain values.

    Returns:
        A dict with always the same keys (None where PLUS has no value):
        ``source``; ``output_spacing_mm`` [x, y, z]; ``output_origin_mm`` [x, y, z];
        ``output_extent_voxels`` [6 ints]; ``clip_rectangle_origin_px`` [x, y] (default [0, 0]);
        ``clip_rectangle_size_px`` [w, h] (default [0, 0] = whole frame); ``fan_angles_deg``
        [a0, a1] (None = no fan clipping, as PLUS's ``0 0``); ``fan_origin_px`` [x, y] (default
        [0, 0]); ``fan_radius_start_px`` (0), ``fan_radius_stop_px`` (500);
        ``fan_angles_auto_detect`` (False); ``interpolation`` "nearest" | "linear" (PLUS default
        NEAREST_NEIGHBOR); ``compounding`` "mean" | "max" | "latest" | "importance_mask" (default
        "mean"); ``fill_holes`` (False); ``pixel_rejection_threshold`` (None = off);
        ``skip_interval`` (1); ``reference_frame``, ``image_frame`` (coordinate frame names);
        ``plus_attributes`` {name: text} as written.

    Raises:
        FileFormatError: no such file, not XML, no (or several) VolumeReconstruction elements,
            a malformed value (PLUS would warn and ignore it; DC2 refuses).
    """
    p = Path(path)
    el = _element(p)
    fan = _vector(el, "FanAnglesDeg", 2, p) or _vector(el, "FanAngles", 2, p)  # FanAngles: deprecated spelling
    origin = _vector(el, "FanOriginPixel", 2, p) or _vector(el, "FanOrigin", 2, p) or [0.0, 0.0]
    stop = _vector(el, "FanRadiusStopPixel", 1, p) or _vector(el, "FanDepth", 1, p) or [500.0]
    start = _vector(el, "FanRadiusStartPixel", 1, p) or [0.0]
    compounding = _choice(el, "CompoundingMode", _COMPOUNDING, p)
    if compounding is None:  # PLUS's deprecated Calculation / Compounding attributes, then MEAN
        calc = _choice(el, "Calculation", {"WEIGHTED_AVERAGE": "mean", "MAXIMUM": "max"}, p)
        comp = _choice(el, "Compounding", {"ON": True, "OFF": False}, p)
        compounding = "max" if calc == "max" else ("latest" if comp is False else "mean")
    reject = _vector(el, "PixelRejectionThreshold", 1, p)
    skip = _vector(el, "SkipInterval", 1, p, cast=int)
    return {
        "source": str(p),
        "output_spacing_mm": _vector(el, "OutputSpacing", 3, p),
        "output_origin_mm": _vector(el, "OutputOrigin", 3, p),
        "output_extent_voxels": _vector(el, "OutputExtent", 6, p, cast=int),
        "clip_rectangle_origin_px": _vector(el, "ClipRectangleOrigin", 2, p, cast=int) or [0, 0],
        "clip_rectangle_size_px": _vector(el, "ClipRectangleSize", 2, p, cast=int) or [0, 0],
        "fan_angles_deg": None if fan is None or fan == [0.0, 0.0] else fan,
        "fan_origin_px": origin,
        "fan_radius_start_px": start[0],
        "fan_radius_stop_px": stop[0],
        "fan_angles_auto_detect": _choice(el, "EnableFanAnglesAutoDetect", {"TRUE": True, "FALSE": False}, p, False),
        "interpolation": _choice(el, "Interpolation", _INTERPOLATION, p, "nearest"),
        "compounding": compounding,
        "fill_holes": _choice(el, "FillHoles", {"ON": True, "OFF": False}, p, False),
        "pixel_rejection_threshold": None if reject is None else reject[0],
        "skip_interval": max(1, skip[0]) if skip else 1,
        "reference_frame": el.get("ReferenceCoordinateFrame"),
        "image_frame": el.get("ImageCoordinateFrame"),
        "plus_attributes": dict(el.attrib),
    }


def plus_imaging_field(settings: dict, shape) -> np.ndarray:
    """(H, W) bool: the pixels PLUS pastes under ``settings`` (:func:`read_plus_settings`) for
    frames of ``shape`` (H, W) (rules in the module docstring). A field with no pixel is allowed
    here; compounding refuses it."""
    h, w = (int(v) for v in shape)
    rows, cols = np.mgrid[0:h, 0:w]
    field = np.ones((h, w), dtype=bool)
    (ox, oy), (sw, sh) = settings["clip_rectangle_origin_px"], settings["clip_rectangle_size_px"]
    if sw > 0 and sh > 0:
        x0, x1 = sorted((math.ceil(ox), math.floor(ox + sw)))
        y0, y1 = sorted((math.ceil(oy), math.floor(oy + sh)))
        field &= (cols >= x0) & (cols <= x1) & (rows >= y0) & (rows <= y1)
    fan = settings.get("fan_angles_deg")
    if fan is not None and (fan[0] != 0.0 or fan[1] != 0.0):
        lo, hi = sorted(math.tan(math.radians(a)) for a in fan)
        x = cols - float(settings["fan_origin_px"][0])
        y = rows - float(settings["fan_origin_px"][1])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = x / y
            outside = (y < 0) | (ratio < lo) | (ratio > hi)  # NaN (the origin pixel) compares False: kept
        r2 = x * x + y * y
        field &= ~outside & (r2 >= settings["fan_radius_start_px"] ** 2) & (r2 <= settings["fan_radius_stop_px"] ** 2)
    return field
