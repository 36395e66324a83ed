"""Appearance families: how the gland and its surroundings look, apart from the anatomy and the probe.

The default simulator draws one look (``classic``): a peripheral zone about 4.8 dB brighter than
the soft tissue around it, a bright capsule line (the periprostatic fat shell), a transition zone
3.3 dB darker than the peripheral zone, few calcifications. Real glands differ: hypo-, iso- or
hyperechoic to their surroundings, with or without a visible capsule, a transition zone that may
not show, shadows behind calcifications along the surgical capsule, other speckle and other
gain/TGC settings. A family is a set of ranges; each case draws its :class:`Appearance` from them
on its own random stream, so choosing a family never changes what a case draws otherwise, and no
family (or ``classic``) gives the default simulator bit for bit.

Every value of an :class:`Appearance`:

- ``gland_db``: echo amplitude of the peripheral zone relative to the soft tissue, dB (classic
  +4.77: 0.95 against 0.55 in :data:`~.phantom.TISSUES`);
- ``tz_db``: the transition zone relative to the peripheral zone, dB (classic -3.29; 0 = it does
  not show);
- ``capsule``: brightness of the capsule line, 0 (absent: the fat shell is soft tissue) to 1 (the
  classic sparse bright shell);
- ``gland_texture`` / ``tissue_texture``: amplitude of the smooth log-echo heterogeneity inside
  the gland / elsewhere (classic 0.12 / 0.30);
- ``density_scale``: scatterer density of soft tissue and gland times this (below 1: sparser,
  more granular speckle);
- ``psf_axial`` / ``psf_lateral``: in-plane PSF widths times these (larger: coarser speckle, as a
  probe of lower bandwidth or a worse focus gives);
- ``gain_db``: added to the probe's gain; ``tgc_error``: added to the attenuation the TGC
  assumes, dB/cm/MHz (negative: the depth grows dark, positive: bright);
- ``extra_calcs``, ``calc_radius_mm``, ``calc_attenuation``, ``calc_echo``: calcifications added
  along the transition zone's border (corpora amylacea on the surgical capsule), their radius
  range (mm), and the attenuation (dB/cm/MHz; classic 25: the shadow behind) and echo amplitude
  (classic 6) of every calcification.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import DC2Error
from .phantom import N_TISSUES, TISSUES, Phantom

SOFT, FAT, PZ, TZ, CALC = 0, 1, 2, 3, 10
_CLASSIC_GLAND_DB = 20 * math.log10(TISSUES[PZ][1] / TISSUES[SOFT][1])
_CLASSIC_TZ_DB = 20 * math.log10(TISSUES[TZ][1] / TISSUES[PZ][1])


@dataclass(frozen=True)
class Appearance:
    """The drawn look of one case (see the module docstring for every value)."""

    family: str
    gland_db: float = _CLASSIC_GLAND_DB
    tz_db: float = _CLASSIC_TZ_DB
    capsule: float = 1.0
    gland_texture: float = 0.12
    tissue_texture: float = 0.30
    density_scale: float = 1.0
    psf_axial: float = 1.0
    psf_lateral: float = 1.0
    gain_db: float = 0.0
    tgc_error: float = 0.0
    extra_calcs: int = 0
    calc_radius_mm: tuple[float, float] = (0.8, 1.8)
    calc_attenuation: float = TISSUES[CALC][3]
    calc_echo: float = TISSUES[CALC][1]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["calc_radius_mm"] = list(self.calc_radius_mm)
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}

    def tissue_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-label (echo, density, attenuation) float32 arrays of :data:`~.phantom.TISSUES`, this look."""
        echo = np.array([TISSUES[k][1] for k in range(N_TISSUES)], dtype=np.float64)
        dens = np.array([TISSUES[k][2] for k in range(N_TISSUES)], dtype=np.float64)
        att = np.array([TISSUES[k][3] for k in range(N_TISSUES)], dtype=np.float64)
        soft = echo[SOFT]
        echo[PZ] = soft * 10 ** (self.gland_db / 20)
        echo[TZ] = echo[PZ] * 10 ** (self.tz_db / 20)
        c = float(np.clip(self.capsule, 0.0, 1.0))
        echo[FAT] = soft + c * (TISSUES[FAT][1] - soft)
        dens[FAT] = dens[SOFT] + c * (TISSUES[FAT][2] - dens[SOFT])
        for k in (SOFT, PZ, TZ):
            dens[k] = min(1.0, dens[k] * self.density_scale)
        att[CALC] = self.calc_attenuation
        echo[CALC] = self.calc_echo
        return echo.astype(np.float32), dens.astype(np.float32), att.astype(np.float32)


@dataclass(frozen=True)
class AppearanceFamily:
    """A named look: each :class:`Appearance` value fixed or drawn uniformly from ``(low, high)``."""

    name: str
    description: str
    ranges: dict

    def draw(self, rng: np.random.Generator) -> Appearance | None:
        """One case's look (None for ``classic``: the default simulator, untouched)."""
        if not self.ranges:
            return None
        known = {f.name for f in fields(Appearance)} - {"family"}
        vals = {}
        for key in sorted(self.ranges):  # a fixed order: a case replays exactly
            if key not in known:
                raise DC2Error(f"appearance family {self.name}: unknown value {key!r}")
            v = self.ranges[key]
            if key == "calc_radius_mm":
                vals[key] = tuple(float(x) for x in v)
            elif key == "extra_calcs":
                vals[key] = int(rng.integers(v[0], v[1] + 1)) if isinstance(v, tuple) else int(v)
            elif isinstance(v, tuple):
                vals[key] = float(rng.uniform(v[0], v[1]))
            else:
                vals[key] = float(v)
        return Appearance(family=self.name, **vals)


#: The appearance families (docs/simulator.md shows a frame of each).
APPEARANCE_FAMILIES: dict[str, AppearanceFamily] = {f.name: f for f in (
    AppearanceFamily("classic", "today's look: peripheral zone 4.8 dB above the soft tissue, bright capsule line, "
                     "transition zone 3.3 dB darker, few calcifications", {}),
    AppearanceFamily("hypo", "gland barely darker than its surroundings (1-3.5 dB), capsule absent or faint, "
                     "transition zone faint, finer speckle", {
                         "gland_db": (-3.5, -1.0), "tz_db": (-2.0, 0.0), "capsule": (0.0, 0.15),
                         "gland_texture": (0.08, 0.16), "tissue_texture": (0.15, 0.3),
                         "psf_axial": (0.8, 1.0), "psf_lateral": (0.8, 1.1)}),
    AppearanceFamily("iso-no-capsule", "gland isoechoic to its surroundings (+-1 dB), no capsule line; the "
                     "transition zone and a steadier texture are the only cues", {
                         "gland_db": (-1.0, 1.0), "tz_db": (-3.0, -1.0), "capsule": 0.0,
                         "gland_texture": (0.06, 0.12), "tissue_texture": (0.25, 0.4)}),
    AppearanceFamily("hyper", "gland clearly brighter than its surroundings (6-10 dB), capsule faint, "
                     "transition zone from hidden to dark", {
                         "gland_db": (6.0, 10.0), "tz_db": (-5.0, 0.0), "capsule": (0.0, 0.4),
                         "tissue_texture": (0.2, 0.35)}),
    AppearanceFamily("shadowed", "bright calcifications along the transition zone's border (4-10, 0.8-2.2 mm) "
                     "with dark acoustic shadows behind them; classic-like contrast, medium capsule", {
                         "gland_db": (2.5, 5.0), "tz_db": (-4.0, -1.0), "capsule": (0.4, 0.9),
                         "extra_calcs": (4, 10), "calc_radius_mm": (0.8, 2.2), "calc_attenuation": (40.0, 80.0),
                         "calc_echo": (10.0, 16.0)}),
    AppearanceFamily("soft-tz", "transition zone that does not show (within 0.7 dB of the peripheral zone); "
                     "classic-like contrast, capsule medium", {
                         "gland_db": (3.0, 5.5), "tz_db": (-0.7, 0.7), "capsule": (0.3, 0.8)}),
    AppearanceFamily("coarse", "coarse granular speckle (PSF 1.4-2.2x laterally, 1.2-1.7x axially, scatterers "
                     "at 0.2-0.45 of their density) as from a lower-bandwidth probe; classic-like contrast", {
                         "gland_db": (3.0, 5.5), "capsule": (0.4, 0.9), "density_scale": (0.2, 0.45),
                         "psf_axial": (1.2, 1.7), "psf_lateral": (1.4, 2.2)}),
    AppearanceFamily("gain-tgc", "badly set gain (-10..+8 dB) and TGC (the depth too dark or too bright, "
                     "-0.35..+0.3 dB/cm/MHz off); classic tissue contrast, capsule medium to bright", {
                         "gain_db": (-10.0, 8.0), "tgc_error": (-0.35, 0.3), "capsule": (0.4, 1.0)}),
)}


def appearance_family(name: str) -> AppearanceFamily:
    """The family called ``name``, or a :class:`DC2Error` listing the known ones."""
    if name not in APPEARANCE_FAMILIES:
        raise DC2Error(f"unknown appearance family {name!r}; known: {', '.join(APPEARANCE_FAMILIES)}")
    return APPEARANCE_FAMILIES[name]


def parse_mix(text: str) -> tuple[str, ...]:
    """``"all"``, ``"all-but:NAME[,NAME]"`` or ``"NAME,NAME,..."`` -> the family names of a mix."""
    text = str(text).strip()
    if text == "all":
        return tuple(APPEARANCE_FAMILIES)
    if text.startswith("all-but:"):
        out = [n.strip() for n in text[len("all-but:"):].split(",") if n.strip()]
        for n in out:
            appearance_family(n)
        names = tuple(n for n in APPEARANCE_FAMILIES if n not in out)
    else:
        names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
        for n in names:
            appearance_family(n)
    if not names:
        raise DC2Error(f"an appearance mix needs at least one family, got {text!r}")
    return names


def family_for_case(mix: tuple[str, ...], seed: int) -> str:
    """The family case ``seed`` draws from ``mix`` (its own random stream)."""
    return mix[int(np.random.default_rng([int(seed), 0xA99F]).integers(len(mix)))]


def appearance_for_case(family: str | Appearance | None, seed: int) -> Appearance | None:
    """A case's :class:`Appearance`: a family name drawn on the case's stream, an Appearance as
    given, None (and ``classic``) for the default look."""
    if family is None or isinstance(family, Appearance):
        return family
    return appearance_family(family).draw(np.random.default_rng([int(seed), 0xA99E]))


def add_calcifications(phantom: Phantom, app: Appearance, patient_seed: int) -> Phantom:
    """The phantom with ``app.extra_calcs`` calcifications on the transition zone's border.

    Drawn on the patient's own stream (two sweeps of a patient under one look share them); each
    one lies in the gland (tried up to 20 times). The mask is the gland's shape and does not change.
    """
    if app.extra_calcs <= 0:
        return phantom
    rng = np.random.default_rng([int(patient_seed), 0xCA1C])
    shift = phantom.rotation[:, 1] * 0.25 * phantom.axes[1]
    rows = []
    for _ in range(app.extra_calcs):
        for _try in range(20):
            d = rng.normal(0, 1, 3)
            d /= np.linalg.norm(d)
            pos = phantom.center + shift + phantom.rotation @ (d * phantom.axes * phantom.tz_scale * rng.uniform(0.9, 1.05))
            r = float(rng.uniform(*app.calc_radius_mm))
            if phantom.prostate_inside(pos[None])[0]:
                rows.append([*pos, r])
                break
    calcs = np.concatenate([phantom.calcs.reshape(-1, 4), np.array(rows).reshape(-1, 4)])
    return replace(phantom, calcs=calcs)
