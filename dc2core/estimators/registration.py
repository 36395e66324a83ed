"""In-plane motion by rigid registration of adjacent frames on the imaging field.

Method (per gap ``i``, frames ``a = I_i`` and ``b = I_(i+1)``):

1. Each frame is resampled once onto an isotropic *working grid* of pixel ``s_w`` mm
   (default: the frame's larger pixel, coarsened so the working frame's larger side is at
   most ``max_side`` pixels), after a Gaussian anti-alias blur. Working pixel ``(r, c)``
   lies at ``(c s_w, r s_w, 0)`` mm: the same origin as the image frame (the centre of the
   first pixel), so a rigid motion of the image frame is a rigid warp of the working grid,
   whatever the input's pixel aspect ratio.
2. The imaging field (``sweep.field``, else :func:`dc2core.field.detect_field`) is
   resampled alike and eroded by ``erode_mm``, so the fan's static border (the same in
   both frames, whatever the probe does) does not pull the estimate towards zero.
3. The rigid warp maximising the zero-mean normalised correlation of the two frames over
   the field (the ECC criterion of Evangelidis & Psarakis 2008), by inverse-compositional
   Gauss-Newton (Baker & Matthews 2004) on up to ``max_points`` field pixels, coarse to
   fine over a ``levels``-level pyramid, initialised at the coarsest level by phase
   correlation. The template is ``b``, so its gradients and Hessian are computed once per
   frame and each iteration costs one bicubic sampling of ``a`` at those points.

   It was chosen over ``cv2.findTransformECC`` and DIS optical flow + a robust rigid fit by
   measuring all three on simulated sweeps (docs/evaluation.md, "Registration"): at full
   resolution OpenCV's ECC is as accurate but about 4 times slower, and DIS is less accurate.

Convention (exact, tested by known answers in tests/estimators/test_registration.py): the
in-plane part of the gap's motion ``M = inv(F_i) @ F_(i+1)`` maps a point ``p'`` of frame
``i+1`` to ``p = R p' + t`` in frame ``i`` (``R = Rz(az)``, ``t = (tx, ty)``), so
``I_(i+1)(p') = I_i(R p' + t)``. The registration finds the warp ``W q = R q + d``
(working pixels) with ``a(W q) = b(q)``; hence ``R`` is the rotation,
``az = atan2(R[1,0], R[0,0])`` (x along columns, y along rows: the rotation about the
image frame's origin, the first pixel, turning +x towards +y), and ``t = s_w d``.
"""
from __future__ import annotations

import math
import threading
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import DC2Error
from .base import MotionEstimate, motion_estimate, save_json

__all__ = ["RegistrationConfig", "WorkingGrid", "working_grid", "register_pair", "register_sweep", "shared_registrations", "FrameRegistration", "sweep_field",
           "warp_to_params", "params_to_warp", "RegistrationEstimator"]


@dataclass(frozen=True)
class RegistrationConfig:
    """Settings of the in-plane registration.

    Attributes:
        max_side: largest side (pixels) of the working grid; the frame is coarsened to fit.
        levels: pyramid levels (1 = the working grid only); each level halves the grid.
        iterations: Gauss-Newton iterations per level (at most).
        eps: convergence threshold: an update below ``eps`` pixels (and ``eps / 100`` rad) stops a level.
        max_points: template points per level (the field's pixels, evenly thinned to this many).
        erode_mm: the field is shrunk by this much (mm) before it is used.
        phase_init: initialise by phase correlation at the coarsest level (else identity).
    """

    max_side: int = 640
    levels: int = 3
    iterations: int = 20
    eps: float = 2e-3
    max_points: int = 40000
    erode_mm: float = 2.0
    phase_init: bool = True

    def __post_init__(self):
        checks = (("max_side", self.max_side >= 16), ("levels", 1 <= self.levels <= 5),
                  ("iterations", self.iterations >= 1), ("eps", self.eps > 0),
                  ("max_points", self.max_points >= 64), ("erode_mm", self.erode_mm >= 0))
        for name, ok in checks:
            if not ok:
                raise DC2Error(f"registration setting {name} is out of range, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "RegistrationConfig":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise DC2Error(f"unknown registration settings {unknown}; known: {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True)
class WorkingGrid:
    """The isotropic grid frames are registered on.

    Attributes:
        pixel_mm: ``s_w``, mm per working pixel (both axes).
        shape: (rows, cols) of the working grid.
        scale: (kx, ky) source pixels per working pixel along columns and rows.
    """

    pixel_mm: float
    shape: tuple[int, int]
    scale: tuple[float, float]

    def resample(self, frame, *, interpolation=None) -> np.ndarray:
        """(H, W) frame -> float32 working image (anti-aliased; pixel-0 centres aligned)."""
        import cv2

        f = np.asarray(frame, dtype=np.float32)
        if f.ndim != 2:
            raise DC2Error(f"a frame to register must be (H, W), got shape {f.shape}")
        kx, ky = self.scale
        sx, sy = max((kx - 1.0) * 0.5, 0.0), max((ky - 1.0) * 0.5, 0.0)
        if sx > 0.05 or sy > 0.05:
            f = cv2.GaussianBlur(f, (0, 0), sigmaX=max(sx, 1e-3), sigmaY=max(sy, 1e-3))
        m = np.array([[kx, 0.0, 0.0], [0.0, ky, 0.0]])
        flag = cv2.INTER_LINEAR if interpolation is None else interpolation
        return cv2.warpAffine(f, m, (self.shape[1], self.shape[0]), flags=flag | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def field(self, field, erode_mm: float) -> np.ndarray:
        """(H, W) bool field -> (rows, cols) uint8 working mask, shrunk by ``erode_mm``."""
        import cv2

        w = self.resample(np.asarray(field, dtype=np.float32))
        inside = (w > 0.999).astype(np.uint8)
        r = int(math.ceil(erode_mm / self.pixel_mm))
        if r > 0:
            inside = cv2.erode(inside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)),
                               borderType=cv2.BORDER_CONSTANT, borderValue=0)
        return inside


def working_grid(shape, spacing, max_side: int) -> WorkingGrid:
    """The working grid of frames of ``shape`` (H, W) pixels at ``spacing`` (sx, sy) mm."""
    h, w = (int(v) for v in shape)
    sx, sy = (float(v) for v in spacing)
    if not (sx > 0 and sy > 0 and math.isfinite(sx) and math.isfinite(sy)):
        raise DC2Error(f"registration needs a positive pixel spacing, got {spacing}")
    s = max(sx, sy, (w - 1) * sx / (max_side - 1), (h - 1) * sy / (max_side - 1))
    cols = int(math.floor((w - 1) * sx / s + 1e-9)) + 1
    rows = int(math.floor((h - 1) * sy / s + 1e-9)) + 1
    return WorkingGrid(pixel_mm=s, shape=(rows, cols), scale=(s / sx, s / sy))


def warp_to_params(warp, pixel_mm: float) -> np.ndarray:
    """(2, 3) working-grid warp ``W`` with ``a(W q) = b(q)`` -> (tx mm, ty mm, az deg) of the gap."""
    w = np.asarray(warp, dtype=np.float64)
    az = math.degrees(math.atan2(w[1, 0], w[0, 0]))
    return np.array([w[0, 2] * pixel_mm, w[1, 2] * pixel_mm, az])


def params_to_warp(tx: float, ty: float, az_deg: float, spacing) -> np.ndarray:
    """(2, 3) pixel warp ``A`` of the source frame with ``b(q) = a(A q)`` (source pixels (col, row))
    for an in-plane motion (tx, ty mm, az deg): ``A = S^-1 [R | t] S`` with ``S = diag(sx, sy)``."""
    sx, sy = (float(v) for v in spacing)
    c, s = math.cos(math.radians(az_deg)), math.sin(math.radians(az_deg))
    return np.array([[c, -s * sy / sx, tx / sx], [s * sx / sy, c, ty / sy]])


def _pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """[finest, ..., coarsest]; ``cv2.pyrDown`` keeps pixel-0 centres aligned (q_fine = 2 q_coarse)."""
    import cv2

    out = [img]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def _mask_pyramid(mask: np.ndarray, levels: int) -> list[np.ndarray]:
    import cv2

    out = [mask]
    for _ in range(levels - 1):
        m = out[-1]
        down = cv2.resize(m.astype(np.float32), ((m.shape[1] + 1) // 2, (m.shape[0] + 1) // 2),
                          interpolation=cv2.INTER_AREA)
        out.append((down > 0.999).astype(np.uint8))
    return out


_ROW = 256
#: A level whose last Gauss-Newton update is larger than this (pixels) did not settle.
UNSETTLED_PIXELS = 0.05
#: Fewest field pixels a pyramid level registers on (a smaller frame uses fewer levels).
MIN_FIELD_PIXELS = 200


def _sample(image: np.ndarray, points: "_Points", w: np.ndarray) -> np.ndarray:
    """(N,) float32 bicubic samples of ``image`` at ``w`` (3 x 3) applied to the points (replicated border).

    Bicubic, not bilinear: linear interpolation biases sub-pixel estimates towards whole pixels
    (on the known-answer frames of the tests it turned a 0.7 degree rotation into 0.67)."""
    import cv2

    x, y = points.x, points.y
    mx = x * np.float32(w[0, 0]) + y * np.float32(w[0, 1]) + np.float32(w[0, 2])
    my = x * np.float32(w[1, 0]) + y * np.float32(w[1, 1]) + np.float32(w[1, 2])
    return cv2.remap(image, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE).reshape(-1)


@dataclass
class _Points:
    """Template points of one pyramid level (the same for every frame of a sweep)."""

    flat: np.ndarray       # (N,) flat pixel indices inside the field
    x: np.ndarray          # (N / 256, 256) float32 columns (a 2-D map for cv2.remap)
    y: np.ndarray          # the rows, alike
    centre: np.ndarray     # (2,) float64 centroid (rotation parameter about it: conditioning)
    dx: np.ndarray         # (N,) float32 col - centre col
    dy: np.ndarray         # (N,) float32 row - centre row


def _points(mask: np.ndarray, max_points: int) -> _Points | None:
    rows, cols = np.nonzero(mask)
    if rows.size > max_points:
        step = int(math.ceil(rows.size / max_points))
        rows, cols = rows[::step], cols[::step]
    if rows.size > _ROW:  # cv2.remap maps are 2-D, under 32767 rows: keep whole rows of _ROW points
        rows, cols = rows[:rows.size // _ROW * _ROW], cols[:cols.size // _ROW * _ROW]
    if rows.size < 16:
        return None
    pts = np.stack([cols, rows], 1).astype(np.float64)
    c = pts.mean(0)
    shape = (rows.size // _ROW, _ROW) if rows.size % _ROW == 0 else (rows.size, 1)
    return _Points(flat=rows * mask.shape[1] + cols, x=pts[:, 0].astype(np.float32).reshape(shape),
                   y=pts[:, 1].astype(np.float32).reshape(shape), centre=c,
                   dx=(pts[:, 0] - c[0]).astype(np.float32), dy=(pts[:, 1] - c[1]).astype(np.float32))


@dataclass
class _Level:
    """One pyramid level of a frame, ready to be the template of a gap."""

    image: np.ndarray      # (h, w) float32, the frame at this level (sampled when it is the moving frame)
    points: _Points | None
    values: np.ndarray | None  # (N,) float32 zero-mean, unit-variance template values
    sd: np.ndarray | None      # (3, N) float32 steepest-descent images (tx, ty, theta about the centre), zero-mean
    hinv: np.ndarray | None    # (3, 3) float64 inverse Gauss-Newton Hessian


def _level(image: np.ndarray, points: _Points | None) -> _Level:
    import cv2

    if points is None:
        return _Level(image, None, None, None, None)
    v = image.reshape(-1)[points.flat]
    sd_v = float(v.std())
    if not sd_v > 1e-6:
        return _Level(image, None, None, None, None)
    # the gradient of the bicubic interpolant (OpenCV's a = -0.75) at the pixel centres:
    # 0.75 (f[n+1] - f[n-1]); a smoothed gradient (Sobel) is shallower and makes Gauss-Newton overshoot
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1, scale=0.75 / sd_v).reshape(-1)[points.flat]
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1, scale=0.75 / sd_v).reshape(-1)[points.flat]
    sd = np.stack([gx, gy, points.dx * gy - points.dy * gx])
    sd -= sd.mean(1, keepdims=True)
    h = (sd @ sd.T).astype(np.float64)
    if np.linalg.cond(h) > 1e12:
        return _Level(image, None, None, None, None)
    return _Level(image, points, (v - v.mean()) / sd_v, sd, np.linalg.inv(h))


def frame_levels(frame_work: np.ndarray, points: list, cfg: "RegistrationConfig") -> list[_Level]:
    """The pyramid of one working frame: a :class:`_Level` per level, finest first."""
    return [_level(img, p) for img, p in zip(_pyramid(frame_work, cfg.levels), points)]


def _rot_about(theta: float, dx: float, dy: float, c) -> np.ndarray:
    """3x3 ``q -> R(theta) (q - c) + c + (dx, dy)``."""
    co, si = math.cos(theta), math.sin(theta)
    m = np.array([[co, -si, 0.0], [si, co, 0.0], [0.0, 0.0, 1.0]])
    m[:2, 2] = np.asarray(c) - m[:2, :2] @ np.asarray(c) + (dx, dy)
    return m


def _phase_init(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """3x3 translation ``q -> q + d`` with ``a(q + d) = b(q)`` by masked phase correlation."""
    import cv2

    win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    m = mask.astype(np.float32)
    ma, mb = a * m, b * m
    (dx, dy), _ = cv2.phaseCorrelate(mb - mb.mean(), ma - ma.mean(), win)
    w = np.eye(3)
    if abs(dx) < a.shape[1] / 4 and abs(dy) < a.shape[0] / 4:
        w[0, 2], w[1, 2] = dx, dy
    return w


def register_pair(a_levels, b_levels, masks, cfg: "RegistrationConfig") -> tuple[np.ndarray, float, bool]:
    """Rigid warp between two frames' pyramids (finest level first; see :func:`frame_levels`).

    Inverse-compositional Gauss-Newton on the zero-mean, unit-variance intensities (the
    criterion ECC maximises; Baker & Matthews 2004), coarse to fine, with ``b`` the template:
    each level finds ``W`` (3 x 3, that level's pixels) with ``a(W q) = b(q)`` over ``b``'s
    field points, updating ``W <- W inv(dW)``; a level starts from the coarser one's ``W``.

    Returns:
        (2, 3) float64 ``W`` on the finest level, the final zero-mean normalised correlation of
        ``a(W q)`` and ``b(q)``, and whether every level settled (a last update under
        :data:`UNSETTLED_PIXELS`, and neither frame flat on the field).
    """
    levels = len(a_levels)
    w = _phase_init(a_levels[-1].image, b_levels[-1].image, masks[-1]) if cfg.phase_init else np.eye(3)
    ok, rho = True, float("nan")
    for lvl in range(levels - 1, -1, -1):
        tpl, moving = b_levels[lvl], a_levels[lvl].image
        if tpl.sd is not None:
            step = np.inf
            for _ in range(cfg.iterations):
                smp = _sample(moving, tpl.points, w)
                sd_s = float(smp.std())
                if not sd_s > 1e-9:
                    break
                err = (smp - smp.mean()) * (1.0 / sd_s) - tpl.values
                dp = tpl.hinv @ (tpl.sd @ err).astype(np.float64)
                w = w @ np.linalg.inv(_rot_about(dp[2], dp[0], dp[1], tpl.points.centre))
                step = max(abs(dp[0]), abs(dp[1]), abs(dp[2]) * 100)
                if step < cfg.eps:
                    break
            ok &= step < UNSETTLED_PIXELS  # still moving by this much after the last iteration: not settled
            if lvl == 0:
                smp = _sample(moving, tpl.points, w)
                rho = float(np.corrcoef(smp, tpl.values)[0, 1]) if smp.std() > 1e-9 else 0.0
        else:
            ok = False
        if lvl > 0:
            w = w.copy()
            w[:2, 2] *= 2.0
    r = w[:2, :2]
    u, _, vt = np.linalg.svd(r)  # the composed warp is rigid up to rounding: make it exactly so
    w[:2, :2] = u @ vt
    return w[:2].copy(), rho, bool(ok)


class FrameRegistration:
    """Register each frame of a sequence to the one before (frame by frame, as a stream arrives).

    Each frame's pyramid is built once and kept for the next pair. :func:`register_sweep` runs it
    over a whole sweep; ``dc2 live`` feeds it one frame at a time.
    """

    def __init__(self, shape, spacing, field, cfg: "RegistrationConfig | None" = None):
        cfg = cfg or RegistrationConfig()
        self.grid = working_grid(tuple(shape), spacing, cfg.max_side)
        self.mask = self.grid.field(field, cfg.erode_mm)
        if int(self.mask.sum()) < MIN_FIELD_PIXELS:
            raise DC2Error(f"the imaging field is too small to register frames: {int(self.mask.sum())} working pixels "
                           f"after shrinking it by {cfg.erode_mm} mm (need {MIN_FIELD_PIXELS}); frames "
                           f"{tuple(shape)} at {tuple(round(float(v), 4) for v in spacing)} mm")
        masks = _mask_pyramid(self.mask, cfg.levels)
        self.masks = [m for k, m in enumerate(masks) if k == 0 or int(m.sum()) >= MIN_FIELD_PIXELS]  # small frames: fewer levels
        self.cfg = replace(cfg, levels=len(self.masks))
        self.points = [_points(m, self.cfg.max_points) for m in self.masks]
        self.prev = None

    def add(self, frame):
        """Take the next frame; None for the first, else (params (3,) tx mm, ty mm, az deg of the
        gap from the previous frame, working-grid warp (2, 3), final correlation, converged)."""
        nxt = frame_levels(self.grid.resample(frame), self.points, self.cfg)
        prev, self.prev = self.prev, nxt
        if prev is None:
            return None
        warp, ecc, ok = register_pair(prev, nxt, self.masks, self.cfg)
        return warp_to_params(warp, self.grid.pixel_mm), warp, ecc, ok


_SHARED = {"depth": 0, "cache": {}}
_SHARED_LOCK = threading.Lock()


@contextmanager
def shared_registrations():
    """Within this context :func:`register_sweep` registers a sweep once per settings: a second
    call with the same frames array, pixel spacing, field and :class:`RegistrationConfig` gets a
    copy of the first's result. A blend's members (:mod:`dc2core.estimators.blend`) each register
    the sweep in-plane with the same settings; this lets them share that work. The cache holds
    the frames it was keyed on (so their ``id`` is not reused) and is emptied when the outermost
    context ends."""
    with _SHARED_LOCK:
        _SHARED["depth"] += 1
    try:
        yield
    finally:
        with _SHARED_LOCK:
            _SHARED["depth"] -= 1
            if _SHARED["depth"] == 0:
                _SHARED["cache"].clear()


def _copy_result(r: dict) -> dict:
    return {k: (v.copy() if isinstance(v, np.ndarray) else list(v) if isinstance(v, list) else v) for k, v in r.items()}


def register_sweep(frames, spacing, field, cfg: "RegistrationConfig | None" = None, *, progress=None) -> dict:
    """In-plane motion of every gap of (T, H, W) ``frames`` (computed once per settings inside
    :func:`shared_registrations`).

    Returns:
        dict with ``params`` (T-1, 3) (tx mm, ty mm, az deg), ``warps`` (T-1, 2, 3) working-grid
        warps, ``ecc`` (T-1,) final normalised correlation, ``failed`` (gaps where a level did
        not settle), ``grid`` (:class:`WorkingGrid`) and ``mask`` (the working field).
    """
    if _SHARED["depth"] > 0:
        fld = None if field is None else np.ascontiguousarray(field, dtype=bool)
        key = (id(frames), np.shape(frames), tuple(float(v) for v in np.ravel(spacing)),
               None if fld is None else (fld.shape, hash(fld.tobytes())), cfg or RegistrationConfig())
        with _SHARED_LOCK:
            hit = _SHARED["cache"].get(key)
        if hit is not None:
            return _copy_result(hit[1])
        out = _register_sweep(frames, spacing, field, cfg, progress=progress)
        with _SHARED_LOCK:
            if _SHARED["depth"] > 0:
                _SHARED["cache"][key] = (frames, _copy_result(out))
        return out
    return _register_sweep(frames, spacing, field, cfg, progress=progress)


def _register_sweep(frames, spacing, field, cfg, *, progress=None) -> dict:
    frames = np.asarray(frames)
    t = frames.shape[0]
    reg = FrameRegistration(frames.shape[1:], spacing, field, cfg)
    out = np.zeros((t - 1, 3))
    warps = np.zeros((t - 1, 2, 3))
    ecc = np.zeros(t - 1)
    failed = []
    if progress is not None:
        progress.stage("motion", total=t - 1)
    reg.add(frames[0])
    for i in range(t - 1):
        out[i], warps[i], ecc[i], ok = reg.add(frames[i + 1])
        if not ok:
            failed.append(i)
        if progress is not None:
            progress.update(i + 1, t - 1)
    return {"params": out, "warps": warps, "ecc": ecc, "failed": failed, "grid": reg.grid, "mask": reg.mask}


def sweep_field(sweep) -> np.ndarray:
    """The sweep's imaging field: ``sweep.field``, else the one fan detector's."""
    if sweep.field is not None:
        return sweep.field
    from ..field import detect_field

    return detect_field(sweep.frames, path=sweep.meta.get("source"))


def registration_warnings(failed, n_gaps) -> list[str]:
    if not failed:
        return []
    return [f"registration: {len(failed)} of {n_gaps} gaps did not settle on every pyramid level (frames flat "
            "or decorrelated there); their in-plane motion is the last estimate"]


@dataclass
class RegistrationEstimator:
    """In-plane motion (tx, ty, az) by registration; out-of-plane (tz, ax, ay) = 0.

    Needs no fitting (a row of Table I: what image registration alone gives). Saved as
    ``{"kind": "registration", "registration": {...}}``.
    """

    config: RegistrationConfig = RegistrationConfig()
    kind = "registration"

    def fit(self, train_sweeps) -> "RegistrationEstimator":
        """Nothing to learn; accepted so :func:`fit_estimator` treats every kind alike."""
        for _ in train_sweeps:
            pass
        return self

    def predict(self, sweep, *, progress=None) -> MotionEstimate:
        sweep.require_frames(2, why="motion estimation")
        reg = register_sweep(sweep.frames, sweep.spacing, sweep_field(sweep), self.config, progress=progress)
        out = np.zeros((sweep.n_frames - 1, 6))
        out[:, [0, 1, 5]] = reg["params"]
        return motion_estimate(out, warnings=registration_warnings(reg["failed"], len(out)),
                               details={"ecc": reg["ecc"], "gaps_not_converged": reg["failed"],
                                        "working_pixel_mm": reg["grid"].pixel_mm})

    def describe(self) -> dict:
        return self.to_dict()

    def to_dict(self) -> dict:
        return {"kind": self.kind, "registration": self.config.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "RegistrationEstimator":
        return cls(RegistrationConfig.from_dict(d.get("registration")))

    def save(self, path):
        return save_json(self.to_dict(), path)
