"""A synthetic male pelvis around the prostate, as analytic shapes in the world frame.

World frame (mm): origin at the point of the anterior rectal wall that the transducer
touches at mid-sweep; ``x`` lateral, ``y`` anterior (the central beam at mid-sweep),
``z`` cranial (base of the gland at +z, apex at -z).

Tissues (label, name, relative echo amplitude, scatterer density, attenuation):
see :data:`TISSUES`. The prostate gland (the mask) is an ellipsoid deformed by
low-order spherical-harmonic-like terms, flattened where it faces the rectum, with a
hypoechoic transition zone, the urethra, and occasional calcifications and cysts.

The rectal wall is a band of fixed thickness around the surface the transducer sweeps
(the probe distends the rectum), so it depends on the probe radius and on the pivot of
the sweep: :class:`Rectum`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

#: label -> (name, echo amplitude, scatterer density in (0, 1], attenuation dB/cm/MHz)
TISSUES: dict[int, tuple[str, float, float, float]] = {
    0: ("soft tissue", 0.55, 0.7, 0.6),
    1: ("periprostatic fat", 1.7, 0.25, 0.6),
    2: ("prostate peripheral zone", 0.95, 1.0, 0.7),
    3: ("prostate transition zone", 0.65, 1.0, 0.7),
    4: ("urethra", 0.22, 1.0, 0.5),
    5: ("urine", 0.004, 1.0, 0.002),
    6: ("bladder wall", 1.2, 1.0, 0.8),
    7: ("seminal vesicle", 0.38, 0.5, 0.6),
    8: ("rectal mucosa", 1.45, 1.0, 0.7),
    9: ("rectal muscle", 0.42, 1.0, 0.8),
    10: ("calcification", 6.0, 1.0, 25.0),
    11: ("cyst", 0.01, 1.0, 0.005),
    12: ("probe gel", 0.0, 1.0, 0.002),
}
N_TISSUES = len(TISSUES)
PROSTATE_LABELS = (2, 3, 4, 10, 11)


def _basis(u: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors -> (N, 12) real spherical-harmonic-like polynomials, degrees 1-3."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    return np.stack([
        x, y, z,
        x * y, y * z, x * z, 3 * z * z - 1, x * x - y * y,
        x * (x * x - 3 * y * y), z * (5 * z * z - 3), y * (5 * z * z - 1), x * y * z,
    ], axis=1)


_DIRECTIONS = np.random.default_rng(12345).normal(size=(20000, 3))
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)


@dataclass(frozen=True)
class Rectum:
    """The rectal wall around the swept transducer surface.

    The transducer (radius ``probe_radius``) tilts about a pivot axis parallel to x through
    ``(0, -probe_radius - pivot_mm, 0)``; a point at in-plane distance ``d`` from the
    swept array centre lies in the probe/gel for ``d < probe_radius`` and in the wall for
    ``probe_radius <= d < probe_radius + wall_mm``.
    """

    probe_radius: float
    pivot_mm: float
    wall_mm: float

    def distance(self, p: np.ndarray) -> np.ndarray:
        py = p[:, 1] + self.probe_radius + self.pivot_mm
        rho = np.hypot(py, p[:, 2])
        return np.hypot(p[:, 0], rho - self.pivot_mm)


@dataclass(frozen=True)
class Phantom:
    """One synthetic patient (all lengths mm, world frame)."""

    patient_id: str
    seed: int
    center: np.ndarray            # (3,) gland centre
    axes: np.ndarray              # (3,) semi-axes before deformation
    rotation: np.ndarray          # (3, 3) gland axes in world (columns)
    coeffs: np.ndarray            # (12,) deformation coefficients of _basis
    flatten: float                # posterior flattening
    tz_scale: float               # transition zone size relative to the gland
    urethra_radius: float
    urethra_bend: float           # anterior bow of the urethra, mm
    bladder_center: np.ndarray
    bladder_axes: np.ndarray
    bladder_wall: float
    sv_centers: np.ndarray        # (2, 3) seminal vesicles
    sv_axes: np.ndarray           # (2, 3)
    sv_rotations: np.ndarray      # (2, 3, 3)
    calcs: np.ndarray             # (K, 4) centre xyz + radius
    cysts: np.ndarray             # (K, 4)
    wall_mm: float                # rectal wall thickness
    fat_mm: float                 # periprostatic fat shell thickness
    texture: np.ndarray           # (M, 5) random wave vectors (kx, ky, kz), phase, weight
    volume_cc: float = field(default=0.0)

    # -- shapes --------------------------------------------------------------
    def _gland_s(self, p: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Normalised radius: < 1 inside the (scaled) gland surface."""
        q = ((p - self.center) @ self.rotation / (self.axes * scale)).astype(np.float32)
        s = np.sqrt(np.einsum("ij,ij->i", q, q))
        u = q / np.maximum(s, 1e-9)[:, None]
        x, y, z = u[:, 0], u[:, 1], u[:, 2]
        c = self.coeffs.astype(np.float32)
        zz = z * z
        f = (c[0] * x + c[1] * y + c[2] * z + x * (c[3] * y + c[5] * z) + c[4] * y * z + c[6] * (3 * zz - 1)
             + c[7] * (x * x - y * y) + c[8] * x * (x * x - 3 * y * y) + c[9] * z * (5 * zz - 3)
             + c[10] * y * (5 * zz - 1) + c[11] * x * y * z)
        f -= np.float32(self.flatten) * np.square(np.minimum(y, 0))
        return s / (1.0 + f)

    @cached_property
    def _radius(self) -> float:
        u = _DIRECTIONS
        f = _basis(u) @ self.coeffs - self.flatten * np.clip(-u[:, 1], 0, None) ** 2
        return float(np.max(np.linalg.norm(u * self.axes, axis=1) * (1 + f))) * 1.03 + 0.5

    def bounding_radius(self) -> float:
        """Radius (mm) of a sphere about :attr:`center` that holds the whole gland.

        The surface is ``|axes * u| (1 + f(u))`` along the unit direction ``u`` (normalised
        coordinates); its maximum over 20k directions, plus 3 % and 0.5 mm.
        """
        return self._radius

    def prostate_inside(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) bool inside the gland (the mask)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(p), dtype=bool)
        rad = self.bounding_radius()
        near = np.sum((p - self.center) ** 2, axis=1) < rad * rad
        if near.any():
            out[near] = self._gland_s(p[near]) < 1.0
        return out

    def _gland_labels(self, pn: np.ndarray, sub: np.ndarray) -> np.ndarray:
        """Labels of points ``pn`` near the gland, given what lies there already (``sub``)."""
        sub = sub.copy()
        s = self._gland_s(pn)
        fat_s = 1.0 + self.fat_mm / float(self.axes.mean())
        sub[(s >= 1) & (s < fat_s) & (sub == 0)] = 1
        idx = np.flatnonzero(s < 1)
        if idx.size == 0:
            return sub
        pi = pn[idx]
        g = np.full(idx.size, 2, np.uint8)
        # transition zone: anterior-central, a smaller copy shifted anteriorly
        shift = self.rotation[:, 1] * 0.25 * self.axes[1]
        g[self._gland_s(pi - shift, scale=self.tz_scale) < 1] = 3
        # urethra: a bowed tube along the gland's z axis
        q = (pi - self.center) @ self.rotation
        zc = np.clip(q[:, 2] / self.axes[2], -1, 1)
        yc = 0.15 * self.axes[1] + self.urethra_bend * (1 - zc * zc)
        g[np.hypot(q[:, 0], q[:, 1] - yc) < self.urethra_radius] = 4
        for c4, lbl in ((self.calcs, 10), (self.cysts, 11)):
            for row in c4:
                g[np.sum((pi - row[:3]) ** 2, axis=1) < row[3] ** 2] = lbl
        sub[idx] = g
        return sub

    def labels(self, p: np.ndarray, rectum: Rectum) -> np.ndarray:
        """(N, 3) world points -> (N,) uint8 tissue labels (see :data:`TISSUES`)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        lab = np.zeros(len(p), dtype=np.uint8)
        # seminal vesicles and bladder
        for c, a, r in zip(self.sv_centers, self.sv_axes, self.sv_rotations):
            q = (p - c) @ r / a
            lab[np.sum(q * q, axis=1) < 1] = 7
        qb = (p - self.bladder_center) / self.bladder_axes
        sb = np.sqrt(np.sum(qb * qb, axis=1))
        lab[sb < 1 + self.bladder_wall / self.bladder_axes.min()] = 6
        lab[sb < 1] = 5
        # gland: fat shell, peripheral zone, transition zone, urethra, calcs, cysts
        rad = self.bounding_radius() + self.fat_mm + 1.0
        near = np.flatnonzero(np.sum((p - self.center) ** 2, axis=1) < rad * rad)
        if near.size:
            lab[near] = self._gland_labels(p[near], lab[near])
        # rectum last: the probe distends it and nothing lies inside the wall
        d = rectum.distance(p)
        lab[d < rectum.probe_radius + rectum.wall_mm] = 9
        lab[d < rectum.probe_radius + 0.35 * rectum.wall_mm] = 8
        lab[d < rectum.probe_radius] = 12
        return lab

    def labels_on_grid(self, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, rectum: Rectum) -> np.ndarray:
        """Labels on the grid ``xs x ys x zs`` (mm, each sorted): (nz, ny, nx) uint8.

        The same as :meth:`labels` at the grid points, evaluated structure by structure
        inside each structure's bounding box (most of the pelvis is background).
        """
        lab = np.zeros((len(zs), len(ys), len(xs)), np.uint8)

        def box(lo, hi):
            sl = [slice(int(np.searchsorted(a, l)), int(np.searchsorted(a, h, side="right"))) for a, l, h in
                  zip((zs, ys, xs), lo[::-1], hi[::-1])]
            if any(s_.start >= s_.stop for s_ in sl):
                return None, None
            zz, yy, xx = np.meshgrid(zs[sl[0]], ys[sl[1]], xs[sl[2]], indexing="ij")
            return tuple(sl), np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)

        for c, a, r in zip(self.sv_centers, self.sv_axes, self.sv_rotations):
            sl, p = box(c - a.max(), c + a.max())
            if sl is not None:
                q = (p - c) @ r / a
                v = lab[sl].reshape(-1)
                v[np.sum(q * q, axis=1) < 1] = 7
                lab[sl] = v.reshape(lab[sl].shape)
        ext = self.bladder_axes + self.bladder_wall * 2
        sl, p = box(self.bladder_center - ext, self.bladder_center + ext)
        if sl is not None:
            v = lab[sl].reshape(-1)
            qb = (p - self.bladder_center) / self.bladder_axes
            sb = np.sqrt(np.sum(qb * qb, axis=1))
            v[sb < 1 + self.bladder_wall / self.bladder_axes.min()] = 6
            v[sb < 1] = 5
            lab[sl] = v.reshape(lab[sl].shape)
        rad = self.bounding_radius() + self.fat_mm + 1.0
        sl, p = box(self.center - rad, self.center + rad)
        if sl is not None:
            v = lab[sl].reshape(-1)
            v[:] = self._gland_labels(p, v)
            lab[sl] = v.reshape(lab[sl].shape)
        big = 1e6
        sl, p = box(np.array([-big, -big, -big]), np.array([big, self.wall_mm + 0.01, big]))
        if sl is not None:
            v = lab[sl].reshape(-1)
            d = rectum.distance(p)
            v[d < rectum.probe_radius + rectum.wall_mm] = 9
            v[d < rectum.probe_radius + 0.35 * rectum.wall_mm] = 8
            v[d < rectum.probe_radius] = 12
            lab[sl] = v.reshape(lab[sl].shape)
        return lab

    def texture_at(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) smooth zero-mean unit-variance random field (tissue heterogeneity)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        k = self.texture[:, :3]
        arg = p @ k.T + self.texture[:, 3]
        return np.cos(arg) @ self.texture[:, 4]


def _rotation(rng: np.random.Generator, deg: float) -> np.ndarray:
    from ..geometry import params_to_matrix

    ang = rng.normal(0.0, deg, 3)
    return params_to_matrix([0, 0, 0, *ang])[:3, :3]


def gland_volume_cc(ph: Phantom, step: float = 0.5) -> float:
    """Volume of the gland by counting ``step``-mm voxels (cc)."""
    ext = ph.bounding_radius()
    g = np.arange(-ext, ext + step / 2, step)
    total = 0
    for z in g:  # slab by slab: bounded memory
        xx, yy = np.meshgrid(g, g, indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1) + ph.center
        total += int(ph.prostate_inside(pts).sum())
    return total * step ** 3 / 1000.0


def sample_phantom(seed: int, *, patient_id: str | None = None) -> Phantom:
    """Draw one synthetic patient; deterministic for ``seed``.

    The gland volume is drawn log-normally (median 25 cc, sigma 0.38: mean about 27 cc)
    and clipped to 15-80 cc; the deformed shape is rescaled to that volume.
    """
    rng = np.random.default_rng([int(seed), 0x9A7])
    target = float(np.clip(25.0 * math.exp(rng.normal(0, 0.38)), 15.0, 80.0))
    base_axes = np.array([22.0, 15.0, 19.0]) * rng.uniform(0.88, 1.12, 3)
    coeffs = np.concatenate([rng.normal(0, 0.03, 3), rng.normal(0, 0.05, 5), rng.normal(0, 0.03, 4)])
    coeffs[2] += 0.06  # base (cranial) wider than apex
    rot = _rotation(rng, 4.0)
    k = rng.normal(0, 1, (24, 3))
    k *= (2 * math.pi / rng.uniform(4.0, 12.0, 24))[:, None] / np.linalg.norm(k, axis=1, keepdims=True)
    texture = np.concatenate([k, rng.uniform(0, 2 * math.pi, (24, 1)), np.full((24, 1), math.sqrt(2 / 24))], axis=1)
    wall = float(rng.uniform(2.5, 4.5))
    gap = float(rng.uniform(0.8, 3.0))
    common = dict(patient_id=patient_id or f"P{int(seed):06d}", seed=int(seed), rotation=rot, coeffs=coeffs,
                  flatten=float(rng.uniform(0.1, 0.3)), tz_scale=float(rng.uniform(0.45, 0.7)),
                  urethra_radius=float(rng.uniform(1.0, 2.0)), urethra_bend=float(rng.uniform(0.0, 4.0)),
                  bladder_wall=float(rng.uniform(1.5, 3.0)), wall_mm=wall, fat_mm=float(rng.uniform(1.0, 2.5)),
                  texture=texture)
    empty = np.zeros((0, 4))
    probe = Phantom(center=np.zeros(3), axes=base_axes, bladder_center=np.full(3, 1e6), bladder_axes=np.ones(3),
                    sv_centers=np.full((2, 3), 1e6), sv_axes=np.ones((2, 3)), sv_rotations=np.stack([np.eye(3)] * 2),
                    calcs=empty, cysts=empty, **common)
    axes = base_axes * (target / gland_volume_cc(probe, step=0.6)) ** (1 / 3)
    probe = replace(probe, axes=axes)
    # posterior extent: place the gland's back surface ``gap`` mm beyond the rectal wall
    ys = np.linspace(-probe.bounding_radius(), 0, 800)
    line = np.stack([np.zeros_like(ys), ys, np.zeros_like(ys)], axis=1)
    back = float(-ys[np.argmax(probe.prostate_inside(line))])
    center = np.array([rng.normal(0, 1.5), wall + gap + back, rng.normal(0, 2.0)])
    a = axes
    bl_axes = np.array([rng.uniform(25, 40), rng.uniform(18, 30), rng.uniform(20, 32)])
    bl_center = center + np.array([rng.normal(0, 3), a[1] * 0.7 + bl_axes[1] * 0.55, a[2] * 0.6 + bl_axes[2] * 0.75])
    sv_c, sv_a, sv_r = [], [], []
    for side in (-1, 1):
        sv_c.append(center + np.array([side * rng.uniform(0.35, 0.6) * a[0], -0.35 * a[1], a[2] * rng.uniform(0.85, 1.05)]))
        sv_a.append(np.array([rng.uniform(9, 14), rng.uniform(3, 5), rng.uniform(5, 8)]))
        from ..geometry import params_to_matrix

        sv_r.append(params_to_matrix([0, 0, 0, rng.normal(-20, 8), 0, side * rng.uniform(10, 30)])[:3, :3])
    def spots(n, rmin, rmax):
        rows = []
        for _ in range(n):
            d = rng.normal(0, 1, 3)
            d /= np.linalg.norm(d)
            pos = center + rot @ (d * a * rng.uniform(0.1, 0.7))
            rows.append([*pos, rng.uniform(rmin, rmax)])
        return np.array(rows).reshape(-1, 4)
    calcs = spots(int(rng.poisson(1.2)) if rng.random() < 0.6 else 0, 0.4, 1.5)
    cysts = spots(int(rng.poisson(0.8)) if rng.random() < 0.35 else 0, 1.0, 4.0)
    ph = replace(probe, center=center, bladder_center=bl_center, bladder_axes=bl_axes, sv_centers=np.array(sv_c),
                 sv_axes=np.array(sv_a), sv_rotations=np.array(sv_r), calcs=calcs, cysts=cysts)
    return replace(ph, volume_cc=gland_volume_cc(ph))
