"""The simulated curvilinear transrectal probe: settings, their ranges, and the fan geometry.

Frames (probe frame, mm): origin at the array's centre of curvature (the fan apex), ``y``
along the central beam (depth), ``x`` lateral, ``z = x cross y`` (elevation). A beam
sample at range ``r`` (from the apex) and steering angle ``theta`` (from the central
beam, positive towards +x) lies at ``(r sin theta, r cos theta, 0)``; the transducer
surface is the arc ``r = radius_mm``.

The image frame is the project's (origin at the centre of pixel (0, 0), pixel (i, j) at
``(j*s, i*s, 0)``); the image is a pure translation of the probe frame
(:attr:`FanGeometry.image_to_probe`), with the fan centred on the columns and its
topmost point on the first rows. Pixels are square (``sx == sy``), sized so the fan
fills the frame.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import DC2Error

SOUND_SPEED_MM_PER_US = 1.540

#: Documented ranges ``name: (low, high)`` from which :func:`sample_probe` draws each case.
PROBE_RANGES: dict[str, tuple[float, float]] = {
    "center_frequency_mhz": (4.0, 9.0),
    "n_cycles": (1.8, 3.0),
    "fan_angle_deg": (100.0, 150.0),
    "radius_mm": (8.0, 14.0),
    "depth_mm": (45.0, 75.0),
    "lateral_fnumber": (1.5, 3.0),
    "lateral_aperture_mm": (10.0, 18.0),
    "elevation_aperture_mm": (3.5, 6.0),
    "elevation_focus_mm": (15.0, 35.0),
    "gain_db": (-6.0, 6.0),
    "dynamic_range_db": (45.0, 65.0),
    "noise_db": (-62.0, -45.0),
    "tgc_db_per_cm_mhz": (0.45, 0.7),
}


#: The settings that are the probe's hardware (array, lens, pulse), not the user's: a clinical
#: dataset made on one probe model has them fixed, while the ones the user or the system sets
#: per exam (frequency within the band, depth, gain, dynamic range, TGC, F-number) vary.
#: ``dc2 simulate-dataset --one-probe`` fixes these (to :class:`ProbeConfig`'s defaults, or
#: to ``--probe`` values).
HARDWARE_SETTINGS = ("radius_mm", "fan_angle_deg", "lateral_aperture_mm", "elevation_aperture_mm",
                     "elevation_focus_mm", "n_cycles")


@dataclass(frozen=True)
class ProbeConfig:
    """Imaging settings of one simulated case (defaults: a C9-5-like endocavity probe).

    Attributes:
        center_frequency_mhz: transmit centre frequency, MHz (speckle size, beam widths).
        n_cycles: pulse length in cycles (axial resolution = n_cycles * wavelength / 2 FWHM).
        fan_angle_deg: full opening angle of the fan, degrees, in (0, 180].
        radius_mm: radius of curvature of the array (transducer surface), mm.
        depth_mm: imaging depth below the transducer surface, mm.
        lateral_fnumber: receive F-number of the dynamic lateral focusing.
        lateral_aperture_mm: full lateral aperture; beyond depth F#*aperture the lateral
            beam widens with depth (constant in angle).
        elevation_aperture_mm: height of the array (elevation lens aperture), mm.
        elevation_focus_mm: depth of the fixed elevation lens focus below the surface, mm.
        gain_db: overall gain added before log compression, dB.
        dynamic_range_db: displayed dynamic range, dB (0 dB -> 255, -DR -> 0).
        noise_db: electronic (thermal) noise level relative to the mean tissue echo at
            the surface, dB (amplified by the TGC, so it shows at depth).
        tgc_db_per_cm_mhz: attenuation the time-gain compensation assumes, dB/cm/MHz.
        height, width: frame size in pixels (rows = depth, columns = lateral).
    """

    center_frequency_mhz: float = 6.5
    n_cycles: float = 2.2
    fan_angle_deg: float = 130.0
    radius_mm: float = 10.0
    depth_mm: float = 60.0
    lateral_fnumber: float = 2.0
    lateral_aperture_mm: float = 14.0
    elevation_aperture_mm: float = 4.5
    elevation_focus_mm: float = 25.0
    gain_db: float = 0.0
    dynamic_range_db: float = 55.0
    noise_db: float = -55.0
    tgc_db_per_cm_mhz: float = 0.5
    height: int = 480
    width: int = 640

    def __post_init__(self) -> None:
        self.validate()

    # -- validation --------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`DC2Error` naming the first setting out of its physical range."""
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise DC2Error(f"probe setting {f.name} must be a finite number, got {v!r}")
        positive = ("center_frequency_mhz", "n_cycles", "radius_mm", "depth_mm", "lateral_fnumber",
                    "lateral_aperture_mm", "elevation_aperture_mm", "elevation_focus_mm", "dynamic_range_db")
        for name in positive:
            if getattr(self, name) <= 0:
                raise DC2Error(f"probe setting {name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.fan_angle_deg <= 180:
            raise DC2Error(f"probe setting fan_angle_deg must be in (0, 180] degrees, got {self.fan_angle_deg}")
        if not 0.5 <= self.center_frequency_mhz <= 30:
            raise DC2Error(f"probe setting center_frequency_mhz must be in [0.5, 30] MHz, got {self.center_frequency_mhz}")
        if self.tgc_db_per_cm_mhz < 0:
            raise DC2Error(f"probe setting tgc_db_per_cm_mhz must be >= 0, got {self.tgc_db_per_cm_mhz}")
        if int(self.height) != self.height or int(self.width) != self.width or self.height < 16 or self.width < 16:
            raise DC2Error(f"frame size must be whole pixels, at least 16 x 16, got {self.height} x {self.width}")
        if self.height * self.width > 4096 * 4096:
            raise DC2Error(f"frame size {self.height} x {self.width} is over the 4096 x 4096 limit")

    # -- conversions -------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    def with_overrides(self, overrides: dict[str, str | float]) -> "ProbeConfig":
        """A copy with ``{name: value}`` replaced (values may be strings, from ``--probe KEY=VALUE``)."""
        known = {f.name: f.type for f in fields(self)}
        changes = {}
        for key, value in overrides.items():
            name = key.strip().replace("-", "_")
            if name not in known:
                raise DC2Error(f"unknown probe setting {key!r}; known: {', '.join(sorted(known))}")
            try:
                changes[name] = int(value) if name in ("height", "width") else float(value)
            except (TypeError, ValueError) as e:
                raise DC2Error(f"probe setting {key} must be a number, got {value!r}") from e
        return replace(self, **changes)

    @property
    def wavelength_mm(self) -> float:
        return SOUND_SPEED_MM_PER_US / self.center_frequency_mhz


def one_probe_overrides(overrides: dict | None = None) -> dict:
    """The overrides of a one-probe-model dataset: :data:`HARDWARE_SETTINGS` at the defaults, then ``overrides``."""
    default = ProbeConfig()
    return {**{k: getattr(default, k) for k in HARDWARE_SETTINGS}, **dict(overrides or {})}


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """``["KEY=VALUE", ...]`` -> dict, with a clear error on a malformed item."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise DC2Error(f"--probe expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def sample_probe(rng: np.random.Generator, *, height: int = 480, width: int = 640) -> ProbeConfig:
    """Draw one case's settings uniformly from :data:`PROBE_RANGES` (frame size fixed)."""
    vals = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PROBE_RANGES.items()}
    return ProbeConfig(**vals, height=int(height), width=int(width))


@dataclass(frozen=True)
class FanGeometry:
    """Where the fan lies in the image, in pixels and mm.

    Attributes:
        spacing: (sx, sy) mm per pixel (equal).
        image_to_probe: (4, 4) translation from the image frame to the probe frame.
        r_min, r_max: ranges (from the apex) of the transducer surface and the deepest sample, mm.
        half_angle: half the fan angle, radians.
    """

    spacing: tuple[float, float]
    image_to_probe: np.ndarray
    r_min: float
    r_max: float
    half_angle: float
    height: int
    width: int

    def pixel_polar(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) range r (mm) and angle theta (rad) of every pixel centre."""
        s = self.spacing[0]
        ii, jj = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        x = jj * s + self.image_to_probe[0, 3]
        y = ii * s + self.image_to_probe[1, 3]
        return np.hypot(x, y), np.arctan2(x, y)

    def field_mask(self) -> np.ndarray:
        """(H, W) bool: pixel centres inside the fan."""
        r, th = self.pixel_polar()
        return (r >= self.r_min) & (r <= self.r_max) & (np.abs(th) <= self.half_angle)


def fan_geometry(probe: ProbeConfig) -> FanGeometry:
    """Pixel size and image placement that make the fan fill a ``height x width`` frame."""
    r0, r1 = probe.radius_mm, probe.radius_mm + probe.depth_mm
    half = math.radians(probe.fan_angle_deg) / 2
    x_half = r1 * math.sin(min(half, math.pi / 2))
    y_top = min(r0 * math.cos(half), r1 * math.cos(half))
    y_bot = r1
    h, w = int(probe.height), int(probe.width)
    s = 1.02 * max(2 * x_half / (w - 1), (y_bot - y_top) / (h - 1))
    x0 = -(w - 1) / 2 * s
    y0 = y_top - 0.5 * ((h - 1) * s - (y_bot - y_top))
    m = np.eye(4)
    m[0, 3], m[1, 3] = x0, y0
    return FanGeometry(spacing=(s, s), image_to_probe=m, r_min=r0, r_max=r1, half_angle=half, height=h, width=w)


# -- probe families (opt-in presets for cross-probe tests) -----------------------------------

#: Per-exam settings a family still draws per case (narrow: they change the image's grey
#: levels, not the beam); everything else is fixed by the family.
FAMILY_EXAM_RANGES: dict[str, tuple[float, float]] = {
    "gain_db": (-3.0, 3.0),
    "dynamic_range_db": (50.0, 60.0),
    "noise_db": (-60.0, -50.0),
    "tgc_db_per_cm_mhz": (0.45, 0.6),
}


@dataclass(frozen=True)
class ProbeFamily:
    """A named probe model: fixed hardware and imaging settings, a typical way of sweeping.

    Attributes:
        name: the ``--probe-family`` key.
        description: one line for ``--help`` and docs/simulator.md.
        settings: :class:`ProbeConfig` fields the family fixes (the others keep ProbeConfig's
            defaults, except :data:`FAMILY_EXAM_RANGES`, drawn per case).
        motion: the sweep kind it is used with by default (:data:`dc2core.simulate.motion.MOTION_KINDS`).
        reversals: long reversals per sweep by default.
    """

    name: str
    description: str
    settings: dict
    motion: str = "freehand"
    reversals: int = 0

    def probe(self, rng: np.random.Generator, *, height: int = 480, width: int = 640) -> ProbeConfig:
        """The family's settings with the per-exam ones drawn from ``rng``."""
        exam = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in FAMILY_EXAM_RANGES.items()}
        return replace(ProbeConfig(height=int(height), width=int(width)), **{**exam, **self.settings})


#: The probe families (docs/simulator.md lists what each one means).
PROBE_FAMILIES: dict[str, ProbeFamily] = {f.name: f for f in (
    ProbeFamily("endocavity", "C9-5-like end-fire endocavity convex array: 6.5 MHz, 10 mm radius, 130 degree fan, "
                "60 mm deep, 4.5 mm elevation lens focused at 25 mm; freehand sweeps about the sphincter",
                {"center_frequency_mhz": 6.5, "n_cycles": 2.2, "fan_angle_deg": 130.0, "radius_mm": 10.0,
                 "depth_mm": 60.0, "lateral_fnumber": 2.0, "lateral_aperture_mm": 14.0,
                 "elevation_aperture_mm": 4.5, "elevation_focus_mm": 25.0}),
    ProbeFamily("microconvex", "high-frequency end-fire micro-convex: 9 MHz, 8 mm radius, 150 degree fan, 45 mm deep, "
                "3.5 mm elevation lens focused at 15 mm; freehand sweeps about the sphincter",
                {"center_frequency_mhz": 9.0, "n_cycles": 2.0, "fan_angle_deg": 150.0, "radius_mm": 8.0,
                 "depth_mm": 45.0, "lateral_fnumber": 1.8, "lateral_aperture_mm": 12.0,
                 "elevation_aperture_mm": 3.5, "elevation_focus_mm": 15.0}),
    ProbeFamily("abdominal", "C5-2-like abdominal curvilinear array: 3.5 MHz, 40 mm radius, 70 degree fan, 100 mm "
                "deep, 10 mm elevation lens focused at 60 mm; fan sweeps (rocked about its head) with a reversal",
                {"center_frequency_mhz": 3.5, "n_cycles": 2.5, "fan_angle_deg": 70.0, "radius_mm": 40.0,
                 "depth_mm": 100.0, "lateral_fnumber": 2.5, "lateral_aperture_mm": 30.0,
                 "elevation_aperture_mm": 10.0, "elevation_focus_mm": 60.0}, motion="fan", reversals=1),
    ProbeFamily("wide-lens", "low-frequency end-fire convex with a tall lens: 3 MHz, 10 mm radius, 90 degree fan, "
                "90 mm deep, 8 mm elevation lens focused at 45 mm; freehand sweeps",
                {"center_frequency_mhz": 3.0, "n_cycles": 2.5, "fan_angle_deg": 90.0, "radius_mm": 10.0,
                 "depth_mm": 90.0, "elevation_aperture_mm": 8.0, "elevation_focus_mm": 45.0}),
)}


def family_motion(family: str | None, motion: str | None, reversals: int | None) -> tuple[str | None, int | None]:
    """The (sweep kind, long reversals) of a case: the values given, else the family's (None
    where that is the default freehand sweep without long reversals, which keeps it bit for bit)."""
    fam = probe_family(family) if family else None
    if motion is None and fam is not None and fam.motion != "freehand":
        motion = fam.motion
    if reversals is None and fam is not None and fam.reversals:
        reversals = fam.reversals
    return motion, reversals


def probe_family(name: str) -> ProbeFamily:
    """The family called ``name``, or a :class:`DC2Error` listing the known ones."""
    if name not in PROBE_FAMILIES:
        raise DC2Error(f"unknown probe family {name!r}; known: {', '.join(sorted(PROBE_FAMILIES))}")
    return PROBE_FAMILIES[name]
