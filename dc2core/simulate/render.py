"""B-mode rendering: a fixed complex scatterer field seen through a moving beam.

Model (per case):

1. **Scatterers.** Complex Gaussian white noise on a fine grid fixed in the world, times
   each tissue's echo amplitude; sparse tissues keep a fraction ``density`` of the voxels
   (scaled by ``1/sqrt(density)``). The grid is pivot-cylindrical (``x``, distance ``rho``
   from the sweep's tilt axis, tilt ``phi``; 0.2 mm in-plane), so the elevation direction
   of every frame of the sweep is the ``phi`` axis (up to the small swing, roll and
   tremor). Speckle moves with the tissue because the field does not move.
2. **Elevational beam.** The field is convolved along ``phi`` (once per case) with the
   two-way elevational amplitude profile: a Gaussian of std ``sigma_e(d)`` at depth ``d``,
   a Gaussian beam whose waist ``0.39 lambda F / H`` sits at the lens focus ``F`` and whose
   width at the surface is ``0.29 H`` (``H`` the elevation aperture); the interpolation's
   own ``0.41 rho dphi`` is taken out, and the filter keeps the variance. A frame then
   samples this field on its plane: the coherent elevational sum of the scatterers, so
   moving out of plane by ``delta`` decorrelates the speckle as the profile dictates.
3. **In-plane PSF**, on the polar beam grid so it follows the fan: Gaussian, axial
   ``sigma = n_cycles lambda / (2 * 2.355)``, lateral ``0.39 lambda max(F#, d / D)``
   (dynamic receive focusing, then a full aperture ``D``), both at least half a pixel,
   applied by FFT.
4. **Attenuation** (tissue-specific dB/cm/MHz, integrated along each beam, round trip: so
   calcifications shadow and urine enhances), **electronic noise** (complex Gaussian),
   **envelope** ``|.|``, **TGC** (a nominal attenuation), **log compression** into the
   dynamic range with gain, **scan conversion** (bilinear) into the Cartesian frame.

No wave propagation is simulated (no refraction, reverberation, side lobes, or
frequency-dependent attenuation of the pulse spectrum); see docs/simulator.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .phantom import N_TISSUES, TISSUES, Phantom, Rectum
from .probe import FanGeometry, ProbeConfig

FIELD_SPACING = (0.2, 0.2)          # mm, in-plane step of the scatterer grid
COARSE_SPACING = 0.5                # mm, tissue label grid
MAX_FIELD_VOXELS = 48_000_000
_TRI = 0.41                         # std of the trilinear-interpolation kernel / grid step
_DB = math.log(10) / 20


def axial_sigma(probe: ProbeConfig) -> float:
    """Two-way axial amplitude PSF std (mm)."""
    return probe.n_cycles * probe.wavelength_mm / 2 / 2.355


def lateral_sigma(probe: ProbeConfig, depth) -> np.ndarray:
    """Two-way lateral amplitude PSF std (mm) at ``depth`` mm below the surface."""
    d = np.maximum(np.asarray(depth, dtype=np.float64), 1.0)
    return 0.39 * probe.wavelength_mm * np.maximum(probe.lateral_fnumber, d / probe.lateral_aperture_mm)


def elevation_sigma(probe: ProbeConfig, depth) -> np.ndarray:
    """Two-way elevational amplitude profile std (mm) at ``depth`` mm below the surface."""
    d = np.maximum(np.asarray(depth, dtype=np.float64), 0.0)
    h, f = probe.elevation_aperture_mm, probe.elevation_focus_mm
    w0 = 0.39 * probe.wavelength_mm * f / h
    wn = 0.29 * h
    if wn <= w0 * 1.0001:
        return np.full_like(d, w0)
    zr = f / math.sqrt((wn / w0) ** 2 - 1)
    return w0 * np.sqrt(1 + ((d - f) / zr) ** 2)


@dataclass
class BeamGrid:
    """Polar sampling of the fan (padded beyond it for the PSF)."""

    r: np.ndarray          # (Nr,) mm from the apex
    theta: np.ndarray      # (Nt,) rad
    sigma_e: np.ndarray    # (Nr,) elevational two-way amplitude std on the central beam, mm

    @property
    def dr(self) -> float:
        return float(self.r[1] - self.r[0])

    @property
    def dtheta(self) -> float:
        return float(self.theta[1] - self.theta[0])


def resolution_floor(geom: FanGeometry) -> float:
    """In-plane PSF std floor (mm): half a pixel, so small frames show band-limited speckle."""
    return 0.5 * geom.spacing[0]


def field_spacing(geom: FanGeometry) -> float:
    """In-plane step (mm) of the scatterer grid: 0.2 mm, or half a pixel for coarse frames."""
    return max(FIELD_SPACING[0], 0.5 * geom.spacing[0])


def psf_sigmas(probe: ProbeConfig, geom: FanGeometry, depth, scale=None) -> tuple[float, np.ndarray]:
    """(axial std mm, lateral std mm at ``depth``) of the in-plane PSF, with the pixel floor.

    ``scale``: (axial, lateral) factors on the probe's widths (an appearance's coarser speckle)."""
    floor = resolution_floor(geom)
    ax, lat = axial_sigma(probe), lateral_sigma(probe, depth)
    if scale is not None:
        ax, lat = ax * float(scale[0]), lat * float(scale[1])
    return max(ax, floor), np.maximum(lat, floor)


def _psf_scale(appearance):
    return None if appearance is None else (appearance.psf_axial, appearance.psf_lateral)


def beam_grid(probe: ProbeConfig, geom: FanGeometry, appearance=None) -> BeamGrid:
    pix = geom.spacing[0]
    gx = field_spacing(geom)
    depths = np.linspace(0, probe.depth_mm, 64)
    sa, sl = psf_sigmas(probe, geom, depths, _psf_scale(appearance))
    s_ax = math.hypot(sa, _TRI * gx)
    # beam samples no sparser than 0.75 of the scatterer grid: a sparser grid point-samples the
    # field, and in-plane motion then decorrelates the speckle instead of shifting it
    dr = min(max(s_ax, 0.8 * pix), 0.75 * gx)
    s_th = np.hypot(sl, _TRI * gx) / (geom.r_min + depths)
    dth = min(max(float(s_th.min()), 0.8 * pix / geom.r_max), 0.75 * gx / (0.5 * (geom.r_min + geom.r_max)))
    pad_r = 3 * s_ax
    pad_t = 3 * float(s_th.max())
    r = np.arange(geom.r_min - pad_r, geom.r_max + pad_r + dr, dr)
    r = r[r > 0.5]
    nt = int(math.ceil((2 * geom.half_angle + 2 * pad_t) / dth)) + 1
    theta = np.linspace(-geom.half_angle - pad_t, geom.half_angle + pad_t, nt)
    sig_t = elevation_sigma(probe, r - geom.r_min)
    return BeamGrid(r=r, theta=theta, sigma_e=sig_t)


@dataclass
class Volumes:
    """The world-fixed volumes one case samples (torch tensors).

    ``field`` lives on a grid in pivot-cylindrical coordinates ``(x, rho, phi)`` about the
    sweep's tilt axis (x through ``(0, pivot_y, 0)``): ``rho`` is the distance from that
    axis and ``phi = atan2(z, y - pivot_y)`` the tilt, so the elevation direction of every
    frame of the sweep is (up to the small swing/roll/tremor) the ``phi`` axis, along which
    the field is pre-filtered with the elevational beam profile.
    """

    field: object          # (1, 2, nphi, nrho, nx) complex amplitude (real, imag), elevation-filtered
    field_origin: np.ndarray   # (x0, rho0, phi0)
    field_step: np.ndarray     # (dx, drho, dphi) mm, mm, rad
    pivot_y: float
    coarse: object         # (1, 3, nz, ny, nx) Cartesian: echo amplitude, attenuation dB/cm/MHz, density
    coarse_origin: np.ndarray
    coarse_step: np.ndarray


def _beam_points(beam: BeamGrid) -> np.ndarray:
    """(1, Nr, Nt, 3) probe-frame points of the beam samples."""
    rr, tt = np.meshgrid(beam.r, beam.theta, indexing="ij")
    x, y = rr * np.sin(tt), rr * np.cos(tt)
    return np.stack([x, y, np.zeros_like(x)], axis=-1)[None]


def _outline(beam: BeamGrid) -> np.ndarray:
    """(N, 3) probe-frame points on the border of the (padded) beam grid."""
    th, r = beam.theta, beam.r
    outline = [np.stack([np.full_like(th, rv), th], 1) for rv in (r[0], r[-1])]
    outline += [np.stack([r, np.full_like(r, tv)], 1) for tv in (th[0], th[-1], 0.0)]
    if th[0] < -math.pi / 2 < th[-1]:
        outline.append(np.stack([r, np.full_like(r, -math.pi / 2)], 1))
        outline.append(np.stack([r, np.full_like(r, math.pi / 2)], 1))
    rt = np.concatenate(outline)
    return np.stack([rt[:, 0] * np.sin(rt[:, 1]), rt[:, 0] * np.cos(rt[:, 1]), np.zeros(len(rt))], 1)


def sweep_bounds(beam: BeamGrid, probe_poses: np.ndarray, pad: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of every sample of every frame, +- 3 elevational stds."""
    emax = 3.0 * float(beam.sigma_e.max())
    pts = _outline(beam)
    pts = np.concatenate([pts + [0, 0, e] for e in (-emax, emax)])
    w = np.einsum("tij,nj->tni", probe_poses[:, :3, :3], pts) + probe_poses[:, None, :3, 3]
    return w.reshape(-1, 3).min(0) - pad, w.reshape(-1, 3).max(0) + pad


def _to_cyl(w, pivot_y):
    """(..., 3) world -> (..., 3) (x, rho, phi); numpy or torch."""
    mod = np if isinstance(w, np.ndarray) else __import__("torch")
    dy = w[..., 1] - pivot_y
    return mod.stack([w[..., 0], mod.sqrt(dy * dy + w[..., 2] * w[..., 2]), mod.arctan2(w[..., 2], dy)], -1)


def _grid(lo: np.ndarray, hi: np.ndarray, step) -> tuple[np.ndarray, np.ndarray]:
    step = np.asarray(step, dtype=np.float64)
    n = np.ceil((hi - lo) / step).astype(int) + 1
    return n, step


def _coarse_volume(phantom, rectum, lo, hi, homogeneous, appearance=None):
    """Tissue (echo, attenuation, density) on the coarse Cartesian grid over the world box [lo, hi].

    Returns the (1, 3, Z, Y, X) float32 tensor and the (3,) float64 step, mm, at which the renderer
    reads it: grid_sample with align_corners=True puts the first and last voxels at ``lo`` and
    ``hi``, so the step is ``(hi - lo) / (n - 1)``. The labels themselves are evaluated at
    ``lo + COARSE_SPACING * k``, which reaches up to one coarse voxel past ``hi``. An
    ``appearance`` (:class:`~.appearance.Appearance`) replaces the tissue tables and the
    heterogeneity amplitudes; None keeps :data:`~.phantom.TISSUES`.
    """
    import torch

    n_c, step_c = _grid(lo, hi, [COARSE_SPACING] * 3)
    axes = [lo[k] + step_c[k] * np.arange(n_c[k]) for k in range(3)]
    echo_t = np.array([TISSUES[k][1] for k in range(N_TISSUES)], dtype=np.float32)
    dens_t = np.array([TISSUES[k][2] for k in range(N_TISSUES)], dtype=np.float32)
    att_t = np.array([TISSUES[k][3] for k in range(N_TISSUES)], dtype=np.float32)
    tex_in, tex_out = 0.12, 0.3
    if appearance is not None:
        echo_t, dens_t, att_t = appearance.tissue_tables()
        tex_in, tex_out = appearance.gland_texture, appearance.tissue_texture
    if homogeneous:
        shape = (int(n_c[2]), int(n_c[1]), int(n_c[0]))
        echo, dens, att = np.ones(shape, np.float32), np.ones(shape, np.float32), np.full(shape, 0.5, np.float32)
    else:
        lab = phantom.labels_on_grid(axes[0], axes[1], axes[2], rectum)
        echo, dens, att = echo_t[lab], dens_t[lab], att_t[lab]
        # smooth heterogeneity (evaluated on a 2 mm grid, upsampled): +-30 % outside the gland, +-12 % in it
        t_axes = [np.linspace(lo[k], lo[k] + step_c[k] * (n_c[k] - 1), max(int(n_c[k] * COARSE_SPACING / 2), 2))
                  for k in range(3)]
        tz, ty, tx = np.meshgrid(t_axes[2], t_axes[1], t_axes[0], indexing="ij")
        tex = phantom.texture_at(np.stack([tx.ravel(), ty.ravel(), tz.ravel()], 1)).reshape(tx.shape)
        tex = torch.nn.functional.interpolate(torch.from_numpy(tex.astype(np.float32))[None, None], size=echo.shape,
                                              mode="trilinear", align_corners=True)[0, 0].numpy()
        inside = np.isin(lab, (2, 3))
        echo = echo * np.exp(np.where(inside, tex_in, tex_out) * tex).astype(np.float32)
    return torch.from_numpy(np.stack([echo, att, dens]).astype(np.float32))[None], (hi - lo) / (n_c - 1)


def build_volumes(phantom: Phantom, rectum: Rectum, probe: ProbeConfig, beam: BeamGrid, probe_poses: np.ndarray,
                  seed: int, *, spacing: float = 0.2, homogeneous: bool = False, appearance=None) -> Volumes:
    """Tissue labels on a coarse Cartesian grid, then the elevation-filtered complex field.

    The field is complex white noise on the pivot-cylindrical grid times the tissue echo
    amplitude (sparse tissues keep a fraction ``density`` of the voxels, scaled by
    ``1/sqrt(density)``), convolved along ``phi`` with a Gaussian of std ``sigma_e(d)``
    (arc length, ``d`` the voxel's depth below the swept transducer surface) less the
    interpolation's own ``0.41 rho dphi``, normalised to keep the variance. ``appearance``: see
    :func:`_coarse_volume`.
    """
    import torch
    import torch.nn.functional as F

    lo, hi = sweep_bounds(beam, probe_poses)
    pivot_y = -probe.radius_mm - rectum.pivot_mm
    # cylindrical bounds of the sampled region
    pts = _outline(beam)
    w = (np.einsum("tij,nj->tni", probe_poses[:, :3, :3], pts) + probe_poses[:, None, :3, 3]).reshape(-1, 3)
    cyl = _to_cyl(w, pivot_y)
    rho_lo = max(float(cyl[:, 1].min()) - 1.0, 1.0)
    depth = np.linspace(0, probe.depth_mm + 5, 128)
    sig = elevation_sigma(probe, depth)
    rho_at = rectum.pivot_mm + probe.radius_mm + depth
    dphi = float(np.min(sig / rho_at))            # arc step <= sigma_e everywhere on the central beam
    pad_phi = 3.5 * float(sig.max()) / rho_lo + 2 * dphi
    c_lo = np.array([cyl[:, 0].min() - 1.0, rho_lo, cyl[:, 2].min() - pad_phi])
    c_hi = np.array([cyl[:, 0].max() + 1.0, cyl[:, 1].max() + 1.0, cyl[:, 2].max() + pad_phi])
    step = np.array([spacing, spacing, dphi])
    n = np.ceil((c_hi - c_lo) / step).astype(int) + 1
    while np.prod(n) > MAX_FIELD_VOXELS:
        step[:2] *= 1.1
        n = np.ceil((c_hi - c_lo) / step).astype(int) + 1
    step = (c_hi - c_lo) / (n - 1)
    nx, nrho, nphi = (int(v) for v in n)

    def draw():  # the scatterers' random numbers, in their fixed order, while the tissue is labelled
        gen = torch.Generator().manual_seed(int(seed) & 0x7FFFFFFFFFFFFFFF)
        re = torch.randn((nphi, nrho, nx), generator=gen)
        im = torch.randn((nphi, nrho, nx), generator=gen)
        return re, im, torch.rand((nphi, nrho, nx), generator=gen)

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="dc2-sim-draw") as pool:
        draws = pool.submit(draw)
        coarse, step_c = _coarse_volume(phantom, rectum, lo, hi, homogeneous, appearance)
        re, im, u = draws.result()
    # tissue amplitude at the cylindrical voxels: sample the coarse volume on a half-resolution grid, upsample
    hx, hr, hp = max(nx // 2, 2), max(nrho // 2, 2), max(nphi // 2, 2)
    gx = torch.linspace(c_lo[0], c_hi[0], hx)
    gr = torch.linspace(c_lo[1], c_hi[1], hr)
    gp = torch.linspace(c_lo[2], c_hi[2], hp)
    P, R_, X = torch.meshgrid(gp, gr, gx, indexing="ij")
    world = torch.stack([X, pivot_y + R_ * torch.cos(P), R_ * torch.sin(P)], -1)
    o = torch.as_tensor(lo, dtype=torch.float32)
    span = torch.as_tensor(hi - lo, dtype=torch.float32)
    g = ((world - o) / span * 2 - 1)[None]
    amp = F.grid_sample(coarse[:, [0, 2]], g, mode="bilinear", padding_mode="border", align_corners=True)
    amp = F.interpolate(amp, size=(nphi, nrho, nx), mode="trilinear", align_corners=True)[0]
    del world, g, P, R_, X
    spec = torch.complex(re, im)
    drop = u >= amp[1]
    del re, im, u
    scale = amp[0].div_(amp[1].clamp_(min=1e-3).sqrt_()).masked_fill_(drop, 0.0)
    del amp, drop
    spec.mul_(scale)
    del scale
    # elevational filter along phi, per (rho, x): Gaussian of std s samples, variance-preserving
    xs = c_lo[0] + step[0] * np.arange(nx)
    rs = c_lo[1] + step[1] * np.arange(nrho)
    d = np.hypot(xs[None, :], rs[:, None] - rectum.pivot_mm) - probe.radius_mm
    s_t = elevation_sigma(probe, d)
    arc = rs[:, None] * step[2]
    s_m = np.sqrt(np.maximum(s_t ** 2 - (_TRI * arc) ** 2, (0.5 * s_t) ** 2)) / arc   # in samples
    s_m = torch.from_numpy(s_m.astype(np.float32))
    spec = torch.fft.fft(spec, dim=0)
    f2 = (torch.fft.fftfreq(nphi) ** 2)[:, None, None]
    h = torch.exp((-2 * math.pi ** 2) * (s_m ** 2)[None] * f2)
    h.mul_(torch.sqrt(nphi / (h * h).sum(0, keepdim=True)))
    spec.mul_(h)
    del h
    spec = torch.fft.ifft(spec, dim=0)
    # (1, 2, nphi, nrho, nx); made contiguous: grid_sample reads a permuted view 2.5x slower
    field = torch.view_as_real(spec).permute(3, 0, 1, 2)[None].contiguous()
    del spec
    return Volumes(field=field, field_origin=c_lo, field_step=step, pivot_y=pivot_y, coarse=coarse,
                   coarse_origin=lo.copy(), coarse_step=step_c)


def _sampler():
    """``sample(volume (1, C, D, H, W) tensor, grid (1, 1, Nr, Nt, 3), padding) -> (C, Nr, Nt)`` tensor.

    The numba kernel (parallel over the points, bit-identical to ``F.grid_sample``) unless
    ``DC2_SIM_TORCH_SAMPLER=1``.
    """
    import os

    import torch
    import torch.nn.functional as F

    if os.environ.get("DC2_SIM_TORCH_SAMPLER") == "1":
        return lambda vol, g, pad: F.grid_sample(vol, g, mode="bilinear", padding_mode=pad, align_corners=True)[0, :, 0]
    from .kernels import sample_trilinear

    def sample(vol, g, pad):
        out = sample_trilinear(vol[0].numpy(), g.reshape(-1, 3).numpy(), border=pad == "border")
        return torch.from_numpy(out).view(vol.shape[1], g.shape[2], g.shape[3])
    return sample


def _to_grid(pose: np.ndarray, origin, step, n):
    """probe_to_world (4, 4) -> (A (3, 3), b (3,)) with ``grid = p @ A + b`` the grid_sample
    coordinates in [-1, 1] (align_corners=True) of probe-frame points ``p``."""
    import torch

    scale = 2.0 / (np.asarray(step) * (np.asarray(n) - 1))
    a = pose[:3, :3].T * scale[None, :]
    b = (pose[:3, 3] - np.asarray(origin)) * scale - 1
    return torch.from_numpy(a.astype(np.float32)), torch.from_numpy(b.astype(np.float32))


@dataclass
class Rendered:
    frames: np.ndarray           # (T, H, W) uint8
    envelope: np.ndarray | None  # (T, Nr, Nt) float32 after TGC, before log (when asked)


def render_frames(vols: Volumes, beam: BeamGrid, probe: ProbeConfig, geom: FanGeometry, probe_poses: np.ndarray,
                  seed: int, *, noise: bool = True, keep_envelope: bool = False, progress=None,
                  appearance=None) -> Rendered:
    """Render every frame of a sweep; ``probe_poses`` (T, 4, 4) probe_to_world mm.

    An ``appearance`` widens the PSF and shifts the gain and the TGC's assumed attenuation by its
    ``psf_*``, ``gain_db`` and ``tgc_error`` (the TGC never below 0)."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed((int(seed) * 7919 + 17) & 0x7FFFFFFFFFFFFFFF)
    f_mhz = probe.center_frequency_mhz
    n_field = vols.field.shape[2:][::-1]
    n_coarse = vols.coarse.shape[2:][::-1]
    pc = _beam_points(beam).astype(np.float32)                             # (1, Nr, Nt, 3), z = 0
    pts_c = torch.from_numpy(pc.reshape(-1, 3))
    pts_xy = pts_c[:, :2].contiguous()
    c_o = torch.as_tensor(vols.field_origin, dtype=torch.float32)
    c_s = torch.as_tensor(2.0 / (vols.field_step * (np.asarray(n_field) - 1)), dtype=torch.float32)
    nr, nt = len(beam.r), len(beam.theta)
    # in-plane PSF transfer functions (FFT along r, then along theta with a per-depth width)
    fr = torch.fft.fftfreq(nr)[:, None]
    sa, sl = psf_sigmas(probe, geom, beam.r - geom.r_min, _psf_scale(appearance))
    gain_db, tgc_att = probe.gain_db, probe.tgc_db_per_cm_mhz
    if appearance is not None:
        gain_db, tgc_att = gain_db + appearance.gain_db, max(0.0, tgc_att + appearance.tgc_error)
    s_ax = sa / beam.dr
    h_ax = torch.exp(-2 * math.pi ** 2 * s_ax ** 2 * fr ** 2)
    ft = torch.fft.fftfreq(nt)[None, :]
    s_lat = torch.from_numpy((sl / beam.r / beam.dtheta).astype(np.float32))[:, None]
    h_lat = torch.exp(-2 * math.pi ** 2 * s_lat ** 2 * ft ** 2)
    depth_cm = torch.from_numpy(((beam.r - geom.r_min).clip(0) / 10).astype(np.float32))[:, None]
    tgc = torch.exp(2 * _DB * f_mhz * tgc_att * depth_cm)
    # scan conversion: pixel (r, theta) -> beam grid coordinates
    pr, pt = geom.pixel_polar()
    gx = (pt - beam.theta[0]) / (beam.theta[-1] - beam.theta[0]) * 2 - 1
    gy = (pr - beam.r[0]) / (beam.r[-1] - beam.r[0]) * 2 - 1
    sc_grid = torch.from_numpy(np.stack([gx, gy], -1).astype(np.float32))[None]
    fan = torch.from_numpy(geom.field_mask())
    coarse = vols.coarse[:, :2].contiguous()     # echo, attenuation (density only shapes the field)
    sample = _sampler()
    inside = torch.from_numpy((beam.r >= geom.r_min).astype(np.float32))[:, None]
    ref = None
    dr_cm = beam.dr / 10
    T = len(probe_poses)
    frames = np.zeros((T, geom.height, geom.width), np.uint8)
    env_all = np.zeros((T, nr, nt), np.float32) if keep_envelope else None
    for i in range(T):
        rot = torch.from_numpy(np.ascontiguousarray(probe_poses[i, :3, :2].T).astype(np.float32))
        tr = torch.from_numpy(probe_poses[i, :3, 3].astype(np.float32))
        world = torch.addmm(tr, pts_xy, rot)
        g = ((_to_cyl(world, vols.pivot_y) - c_o) * c_s - 1).view(1, 1, nr, nt, 3)
        smp = sample(vols.field, g, "zeros")
        s = torch.complex(smp[0], smp[1])                                      # (Nr, Nt)
        s = torch.fft.ifft(torch.fft.fft(s, dim=0) * h_ax, dim=0)
        s = torch.fft.ifft(torch.fft.fft(s, dim=1) * h_lat, dim=1)
        a, b = _to_grid(probe_poses[i], vols.coarse_origin, vols.coarse_step, n_coarse)
        gc = torch.addmm(b, pts_c, a).view(1, 1, nr, nt, 3)
        cs = sample(coarse, gc, "border")
        echo, att = cs[0], cs[1]
        if ref is None:
            ref = float(torch.sqrt((s.abs() ** 2).mean() / (echo ** 2).mean().clamp_min(1e-12)))
        # round-trip attenuation integrated from the surface
        loss = torch.cumsum(att * inside, dim=0) * dr_cm
        s = s * torch.exp(-2 * _DB * f_mhz * loss)
        if noise:
            nl = ref * 10 ** (probe.noise_db / 20) / math.sqrt(2)
            s = s + nl * torch.complex(torch.randn(nr, nt, generator=gen), torch.randn(nr, nt, generator=gen))
        env = s.abs() * tgc
        if env_all is not None:
            env_all[i] = env.numpy()
        db = 20 * torch.log10(env / ref + 1e-6) + gain_db - 0.57 * probe.dynamic_range_db
        img = ((db + probe.dynamic_range_db) / probe.dynamic_range_db).clamp(0, 1)
        out = F.grid_sample(img[None, None], sc_grid, mode="bilinear", padding_mode="zeros", align_corners=True)[0, 0]
        frames[i] = (out * fan * 255 + 0.5).to(torch.uint8).numpy()
        if progress is not None:
            progress(i + 1, T)
    return Rendered(frames=frames, envelope=env_all)
