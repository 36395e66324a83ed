"""Frame preprocessing shared by training and inference: fan ROI crop, resize, normalise.

The paper (Sec. IV-B) crops every frame "without exceeding the imaging field" to the
largest square inside the fan, resizes it to S x S and normalises intensity. Two modes:

- ``mode="pixels"`` (paper): the largest axis-aligned square (in pixels) inside the fan,
  resized to S x S with ``cv2.INTER_AREA``. The physical size of a network pixel then
  depends on the probe and depth setting.
- ``mode="mm"``: an S x S crop at a fixed ``mm_per_pixel``, centred on the paper's square,
  so the speckle scale the network sees does not depend on the probe. Parts of the crop
  outside the image are zero.

Normalisation is the same function at training and inference, with fixed constants
(no per-frame or per-sweep statistics): ``x = (frames / 255 - intensity_mean) / intensity_std``.
Frames are expected on the 0..255 B-mode scale whatever their dtype (uint8 or float32).

Geometry: ``PreprocessGeometry.network_pixel_to_image_mm`` (3x3) maps the homogeneous
network pixel ``(col, row, 1)`` to the image frame ``(x_mm, y_mm, 1)`` of the original
frame (origin at the centre of pixel (0, 0), x along columns, y along rows).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from .errors import SweepError
from .field import detect_field

MODES = ("pixels", "mm")


@dataclass(frozen=True)
class PreprocessConfig:
    """How frames become network input.

    Attributes:
        size: S, output side in network pixels (>= 8).
        mode: "pixels" (paper: largest square in the fan) or "mm" (fixed physical scale).
        mm_per_pixel: network pixel size in mm for mode "mm" (ignored for "pixels").
        intensity_mean, intensity_std: fixed constants of ``(x / 255 - mean) / std``.
        field_threshold: ``threshold`` of :func:`dc2core.field.detect_field` (0..255 scale), the
            fan detector the compounder uses too (with its default, 2, unless told otherwise).
    """

    size: int = 64
    mode: str = "pixels"
    mm_per_pixel: float = 0.3
    intensity_mean: float = 0.2
    intensity_std: float = 0.2
    field_threshold: float = 2.0

    def __post_init__(self):
        if not isinstance(self.size, (int, np.integer)) or isinstance(self.size, bool) or self.size < 8:
            raise ValueError(f"preprocess size must be an integer >= 8, got {self.size!r}")
        if self.mode not in MODES:
            raise ValueError(f"preprocess mode must be one of {MODES}, got {self.mode!r}")
        if not (np.isfinite(self.mm_per_pixel) and self.mm_per_pixel > 0):
            raise ValueError(f"mm_per_pixel must be a positive number, got {self.mm_per_pixel!r}")
        if not (np.isfinite(self.intensity_std) and self.intensity_std > 0):
            raise ValueError(f"intensity_std must be positive, got {self.intensity_std!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PreprocessConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown preprocess settings {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True)
class PreprocessGeometry:
    """Where the network input comes from in one sweep's frames.

    Attributes:
        frame_shape: (H, W) of the original frames, pixels.
        spacing: (sx, sy) mm per original pixel.
        box: (x0, y0, bw, bh) source pixel box (may extend outside the image) resized to S x S.
        size: S.
        field_bbox: (x0, y0, x1, y1) inclusive pixel bounding box of the detected fan.
        field_fraction: fraction of the frame inside the fan.
    """

    frame_shape: tuple[int, int]
    spacing: tuple[float, float]
    box: tuple[int, int, int, int]
    size: int
    field_bbox: tuple[int, int, int, int]
    field_fraction: float

    @property
    def network_pixel_to_image_mm(self) -> np.ndarray:
        """(3, 3): homogeneous (col, row, 1) network pixel -> (x, y, 1) mm in the image frame.

        With INTER_AREA, network pixel c covers source pixel edges
        [x0 + c*bw/S, x0 + (c+1)*bw/S); its centre in pixel-centre coordinates is
        x0 + (c + 0.5) * bw / S - 0.5.
        """
        x0, y0, bw, bh = self.box
        s = self.size
        sx, sy = self.spacing
        return np.array([
            [sx * bw / s, 0.0, sx * (x0 + 0.5 * bw / s - 0.5)],
            [0.0, sy * bh / s, sy * (y0 + 0.5 * bh / s - 0.5)],
            [0.0, 0.0, 1.0],
        ])

    @property
    def network_pixel_mm(self) -> tuple[float, float]:
        """(x, y) size of one network pixel in mm."""
        m = self.network_pixel_to_image_mm
        return float(m[0, 0]), float(m[1, 1])

    @property
    def roi_pixels(self) -> tuple[int, int, int, int]:
        """(row0, col0, row1, col1) half-open source pixel box of the network input, clipped to the frame."""
        x0, y0, bw, bh = self.box
        h, w = self.frame_shape
        return (max(y0, 0), max(x0, 0), min(y0 + bh, h), min(x0 + bw, w))

    def roi_corners_mm(self) -> np.ndarray:
        """(4, 2) image-frame mm of the ROI's corner pixel centres (TL, TR, BR, BL)."""
        s = self.size - 1
        pix = np.array([[0, 0, 1], [s, 0, 1], [s, s, 1], [0, s, 1]], dtype=np.float64)
        return (pix @ self.network_pixel_to_image_mm.T)[:, :2]

    def describe(self) -> dict:
        """Physical summary (mm) used to compare an input with the training data."""
        sx, sy = self.spacing
        x0, y0, x1, y1 = self.field_bbox
        px, py = self.network_pixel_mm
        return {
            "spacing_mm": [sx, sy],
            "depth_mm": float(self.frame_shape[0] * sy),
            "field_width_mm": float((x1 - x0 + 1) * sx),
            "field_depth_mm": float((y1 - y0 + 1) * sy),
            "network_pixel_mm": [px, py],
        }

    def to_dict(self) -> dict:
        return asdict(self)


# -- the network ROI in the fan -----------------------------------------------------------

def largest_square(mask: np.ndarray) -> tuple[int, int, int]:
    """Largest axis-aligned square of True pixels: (x0, y0, side) in pixels.

    Binary search on the side with an integral image (O(H W log min(H, W))); among
    the positions that fit, the one nearest the mask's centroid.
    """
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        raise SweepError("the imaging field is empty: no pixel varies over the sweep (is the sweep blank?)")
    ii = np.zeros((m.shape[0] + 1, m.shape[1] + 1), np.int64)
    ii[1:, 1:] = m.cumsum(0).cumsum(1)

    def fits(k):
        s = ii[k:, k:] - ii[:-k, k:] - ii[k:, :-k] + ii[:-k, :-k]
        return s == k * k  # (H-k+1, W-k+1): top-left corners where a k-square fits

    lo, hi = 1, min(m.shape)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid).any():
            lo = mid
        else:
            hi = mid - 1
    ys, xs = np.nonzero(fits(lo))
    cy, cx = np.argwhere(m).mean(axis=0)
    d = (ys + lo / 2 - cy) ** 2 + (xs + lo / 2 - cx) ** 2
    k = int(np.argmin(d))
    return int(xs[k]), int(ys[k]), int(lo)


def fit_preprocess(sweep, cfg: PreprocessConfig) -> PreprocessGeometry:
    """Find the fan of ``sweep`` and the network ROI in it.

    Args:
        sweep: a :class:`dc2core.sweep.Sweep` (``sweep.field`` is used when given, else
            :func:`dc2core.field.detect_field`).
        cfg: the :class:`PreprocessConfig`.

    Returns:
        The :class:`PreprocessGeometry` (source box, scale, fan summary).
    """
    if not isinstance(cfg, PreprocessConfig):
        raise ValueError(f"cfg must be a PreprocessConfig, got {type(cfg).__name__}")
    path = sweep.meta.get("source") if hasattr(sweep, "meta") else None
    if sweep.field is not None:
        field = sweep.field
        if not field.any():
            raise SweepError("the sweep's imaging field (fan) is empty", path=path)
    else:
        field = detect_field(sweep.frames, threshold=cfg.field_threshold, path=path)
    x0, y0, side = largest_square(field)
    if side < 8:
        raise SweepError(f"the largest square inside the imaging field is only {side} pixels", path=path)
    sx, sy = sweep.spacing
    if cfg.mode == "pixels":
        box = (x0, y0, side, side)
    else:
        cx, cy = x0 + side / 2.0, y0 + side / 2.0  # centre of the paper's square (pixel edges)
        bw = max(1, int(round(cfg.size * cfg.mm_per_pixel / sx)))
        bh = max(1, int(round(cfg.size * cfg.mm_per_pixel / sy)))
        box = (int(round(cx - bw / 2.0)), int(round(cy - bh / 2.0)), bw, bh)
    ys, xs = np.nonzero(field)
    return PreprocessGeometry(
        frame_shape=sweep.shape, spacing=(float(sx), float(sy)), box=tuple(int(v) for v in box),
        size=int(cfg.size), field_bbox=(int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())),
        field_fraction=float(field.mean()))


def apply_preprocess(frames: np.ndarray, geom: PreprocessGeometry, cfg: PreprocessConfig) -> np.ndarray:
    """(T, H, W) frames (0..255) -> (T, S, S) float32 network input.

    Crop ``geom.box`` (zero outside the image), resize with ``cv2.INTER_AREA`` and
    normalise with the fixed constants of ``cfg``.
    """
    import cv2

    f = np.asarray(frames)
    if f.ndim != 3 or tuple(f.shape[1:]) != tuple(geom.frame_shape):
        raise SweepError(f"frames must be (T, {geom.frame_shape[0]}, {geom.frame_shape[1]}) as fitted, got {f.shape}")
    if geom.size != cfg.size:
        raise ValueError(f"geometry was fitted for S={geom.size}, config asks for S={cfg.size}")
    x0, y0, bw, bh = geom.box
    h, w = geom.frame_shape
    crop = np.zeros((f.shape[0], bh, bw), np.float32)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + bw, w), min(y0 + bh, h)
    if sx1 > sx0 and sy1 > sy0:
        crop[:, sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = f[:, sy0:sy1, sx0:sx1]
    s = cfg.size
    out = np.empty((f.shape[0], s, s), np.float32)
    for t in range(f.shape[0]):  # cv2 resizes one 2D image at a time; ~10 us per frame
        out[t] = cv2.resize(crop[t], (s, s), interpolation=cv2.INTER_AREA)
    out *= 1.0 / 255.0
    out -= cfg.intensity_mean
    out *= 1.0 / cfg.intensity_std
    return out


def preprocess_sweep(sweep, cfg: PreprocessConfig) -> tuple[np.ndarray, PreprocessGeometry]:
    """Convenience: fit then apply on all frames -> ((T, S, S) float32, geometry)."""
    geom = fit_preprocess(sweep, cfg)
    return apply_preprocess(sweep.frames, geom, cfg), geom
