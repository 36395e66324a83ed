"""B-mode rendering: a fixed complex scatterer field seen through a moving beam.

Model (per case):

1. **Scatterers.** A complex Gaussian field on a fine Cartesian grid in the world frame
   (``0.2 x 0.2 x 0.5`` mm, x y z; z is the sweep's elevation), times each tissue's echo
   amplitude, with sparse tissues keeping a fraction ``density`` of the voxels (scaled by
   ``1/sqrt(density)``). Trilinear interpolation of this field is the scatterer
   distribution; it is fixed in the world, so speckle moves with the tissue.
2. **Elevational beam.** Each beam sample (range ``r``, angle ``theta``) sums the field at
   ``Ne`` elevation offsets ``u_n sigma_e(d)`` (``u_n`` in [-2, 2]) with Gaussian weights:
   a two-way amplitude profile of standard deviation ``sigma_e(d)``, a Gaussian beam whose
   waist ``0.39 lambda F / H`` sits at the lens focus ``F`` and whose width near the
   surface is ``0.29 H`` (``H`` the elevation aperture). The grid's own correlation
   (``0.41 g_z``) is taken out of ``sigma_e`` so the total is the beam's.
3. **In-plane PSF**, on the polar beam grid so it follows the fan: Gaussian, axial
   ``sigma = n_cycles lambda / (2 * 2.355)``, lateral ``0.39 lambda max(F#, d / D)``
   (dynamic receive focusing, then a full aperture ``D``), applied by FFT.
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

FIELD_SPACING = (0.2, 0.2, 0.5)     # mm, x y z, fine scatterer grid
COARSE_SPACING = 0.5                # mm, tissue label grid
MAX_FIELD_VOXELS = 48_000_000
MAX_NODES = 10                      # elevation samples per beam sample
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
    nodes: np.ndarray      # (Ne,) elevation nodes in units of sigma_e
    sigma_e: np.ndarray    # (Nr,) model elevational std (grid correlation taken out), mm
    weights: np.ndarray    # (Ne, Nr) elevation weights, sum of squares 1 per row

    @property
    def dr(self) -> float:
        return float(self.r[1] - self.r[0])

    @property
    def dtheta(self) -> float:
        return float(self.theta[1] - self.theta[0])


def resolution_floor(geom: FanGeometry) -> float:
    """In-plane PSF std floor (mm): half a pixel, so small frames show band-limited speckle."""
    return 0.5 * geom.spacing[0]


def field_spacing(probe: ProbeConfig, geom: FanGeometry) -> tuple[float, float, float]:
    """Fine scatterer grid (mm, x y z).

    In-plane 0.2 mm (or 0.4 pixel for coarse frames). Along z (elevation) 0.5 mm, or
    coarser when the widest elevational beam would need more than ``MAX_NODES`` samples
    spaced no wider than the grid (sparser samples make the decorrelation curve ripple).
    """
    g = max(FIELD_SPACING[0], 0.4 * geom.spacing[0])
    s_max = float(elevation_sigma(probe, np.linspace(0, probe.depth_mm, 64)).max())
    return (g, g, max(FIELD_SPACING[2], 4 * s_max / (MAX_NODES - 1)))


def psf_sigmas(probe: ProbeConfig, geom: FanGeometry, depth) -> tuple[float, np.ndarray]:
    """(axial std mm, lateral std mm at ``depth``) of the in-plane PSF, with the pixel floor."""
    floor = resolution_floor(geom)
    return max(axial_sigma(probe), floor), np.maximum(lateral_sigma(probe, depth), floor)


def beam_grid(probe: ProbeConfig, geom: FanGeometry) -> BeamGrid:
    pix = geom.spacing[0]
    gx, _, gz = field_spacing(probe, geom)
    depths = np.linspace(0, probe.depth_mm, 64)
    sa, sl = psf_sigmas(probe, geom, depths)
    s_ax = math.hypot(sa, _TRI * gx)
    dr = max(1.0 * s_ax, 0.8 * pix)
    s_th = np.hypot(sl, _TRI * gx) / (geom.r_min + depths)
    dth = max(1.0 * float(s_th.min()), 0.8 * pix / geom.r_max)
    pad_r = 3 * s_ax
    pad_t = 3 * float(s_th.max())
    r = np.arange(geom.r_min - pad_r, geom.r_max + pad_r + dr, dr)
    r = r[r > 0.5]
    nt = int(math.ceil((2 * geom.half_angle + 2 * pad_t) / dth)) + 1
    theta = np.linspace(-geom.half_angle - pad_t, geom.half_angle + pad_t, nt)
    sig_t = elevation_sigma(probe, r - geom.r_min)
    sig = np.sqrt(np.maximum(sig_t ** 2 - (_TRI * gz) ** 2, (0.5 * sig_t) ** 2))
    ne = int(np.clip(math.ceil(4 * sig.max() / gz) + 1, 5, MAX_NODES))
    nodes = np.linspace(-2.0, 2.0, ne)
    w = np.exp(-0.5 * nodes ** 2)[:, None] * np.ones((1, len(r)))
    w /= np.sqrt(np.sum(w * w, axis=0, keepdims=True))
    return BeamGrid(r=r, theta=theta, nodes=nodes, sigma_e=sig, weights=w)


@dataclass
class Volumes:
    """The world-fixed volumes one case samples (torch tensors, (1, C, nz, ny, nx))."""

    field: object          # (1, 2, ...) complex scatterer amplitude (real, imag)
    field_origin: np.ndarray
    field_step: np.ndarray
    coarse: object         # (1, 2, ...) echo amplitude, attenuation dB/cm/MHz
    coarse_origin: np.ndarray
    coarse_step: np.ndarray


def _beam_points(beam: BeamGrid, elevation: bool = True) -> np.ndarray:
    """(Ne, Nr, Nt, 3) probe-frame points of the beam samples (Ne = 1 without elevation)."""
    rr, tt = np.meshgrid(beam.r, beam.theta, indexing="ij")
    x, y = rr * np.sin(tt), rr * np.cos(tt)
    if not elevation:
        return np.stack([x, y, np.zeros_like(x)], axis=-1)[None]
    e = beam.nodes[:, None, None] * beam.sigma_e[None, :, None] * np.ones_like(tt)[None]
    return np.stack([np.broadcast_to(x, e.shape), np.broadcast_to(y, e.shape), e], axis=-1)


def sweep_bounds(beam: BeamGrid, probe_poses: np.ndarray, pad: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of every sample of every frame."""
    th = beam.theta
    r = beam.r
    outline = [np.stack([np.full_like(th, rv), th], 1) for rv in (r[0], r[-1])]
    outline += [np.stack([r, np.full_like(r, tv)], 1) for tv in (th[0], th[-1], 0.0)]
    if th[0] < -math.pi / 2 < th[-1]:
        outline.append(np.stack([r, np.full_like(r, -math.pi / 2)], 1))
        outline.append(np.stack([r, np.full_like(r, math.pi / 2)], 1))
    rt = np.concatenate(outline)
    emax = 2.0 * float(beam.sigma_e.max())
    pts = np.concatenate([np.stack([rt[:, 0] * np.sin(rt[:, 1]), rt[:, 0] * np.cos(rt[:, 1]), np.full(len(rt), e)], 1)
                          for e in (-emax, emax)])
    w = np.einsum("tij,nj->tni", probe_poses[:, :3, :3], pts) + probe_poses[:, None, :3, 3]
    return w.reshape(-1, 3).min(0) - pad, w.reshape(-1, 3).max(0) + pad


def _grid(lo: np.ndarray, hi: np.ndarray, step) -> tuple[np.ndarray, np.ndarray]:
    step = np.asarray(step, dtype=np.float64)
    n = np.ceil((hi - lo) / step).astype(int) + 1
    return n, step


def build_volumes(phantom: Phantom, rectum: Rectum, lo: np.ndarray, hi: np.ndarray, seed: int, *,
                  spacing=FIELD_SPACING, homogeneous: bool = False) -> Volumes:
    """Tissue labels on the coarse grid, then the fine complex scatterer field."""
    import torch

    n_c, step_c = _grid(lo, hi, [COARSE_SPACING] * 3)
    axes = [lo[k] + step_c[k] * np.arange(n_c[k]) for k in range(3)]
    echo_t = np.array([TISSUES[k][1] for k in range(N_TISSUES)], dtype=np.float32)
    dens_t = np.array([TISSUES[k][2] for k in range(N_TISSUES)], dtype=np.float32)
    att_t = np.array([TISSUES[k][3] for k in range(N_TISSUES)], dtype=np.float32)
    if homogeneous:
        shape = (int(n_c[2]), int(n_c[1]), int(n_c[0]))
        echo = np.ones(shape, np.float32)
        dens = np.ones(shape, np.float32)
        att = np.full(shape, 0.5, np.float32)
    else:
        lab = phantom.labels_on_grid(axes[0], axes[1], axes[2], rectum)
        echo, dens, att = echo_t[lab], dens_t[lab], att_t[lab]
        # smooth heterogeneity (evaluated on a 2 mm grid, upsampled): +-30 % outside the gland
        t_axes = [np.linspace(lo[k], lo[k] + step_c[k] * (n_c[k] - 1), max(int(n_c[k] * COARSE_SPACING / 2), 2)) for k in range(3)]
        tz, ty, tx = np.meshgrid(t_axes[2], t_axes[1], t_axes[0], indexing="ij")
        tex = phantom.texture_at(np.stack([tx.ravel(), ty.ravel(), tz.ravel()], 1)).reshape(tx.shape)
        tex = torch.nn.functional.interpolate(torch.from_numpy(tex.astype(np.float32))[None, None], size=echo.shape,
                                              mode="trilinear", align_corners=True)[0, 0].numpy()
        inside = np.isin(lab, (2, 3))
        echo = echo * np.exp(np.where(inside, 0.12, 0.3) * tex).astype(np.float32)
    coarse = torch.from_numpy(np.stack([echo, att]).astype(np.float32))[None]
    # fine field on the same box
    step_f = np.array(spacing, dtype=np.float64)
    n_f = np.ceil((hi - lo) / step_f).astype(int) + 1
    while np.prod(n_f) > MAX_FIELD_VOXELS:
        step_f *= 1.1
        n_f = np.ceil((hi - lo) / step_f).astype(int) + 1
    size = (int(n_f[2]), int(n_f[1]), int(n_f[0]))
    gen = torch.Generator().manual_seed(int(seed) & 0x7FFFFFFFFFFFFFFF)
    amp = torch.nn.functional.interpolate(torch.from_numpy(np.stack([echo, dens]).astype(np.float32))[None], size=size,
                                          mode="trilinear", align_corners=True)[0]
    field = torch.randn((2, *size), generator=gen)
    drop = torch.rand(size, generator=gen) >= amp[1]
    scale = amp[0].div_(amp[1].clamp_(min=1e-3).sqrt_()).masked_fill_(drop, 0.0)
    del amp, drop
    field.mul_(scale)
    del scale
    step_f = (hi - lo) / (n_f - 1)
    step_c = (hi - lo) / (n_c - 1)
    return Volumes(field=field[None], field_origin=lo.copy(), field_step=step_f, coarse=coarse,
                   coarse_origin=lo.copy(), coarse_step=step_c)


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
                  seed: int, *, noise: bool = True, keep_envelope: bool = False, progress=None) -> Rendered:
    """Render every frame of a sweep; ``probe_poses`` (T, 4, 4) probe_to_world mm."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed((int(seed) * 7919 + 17) & 0x7FFFFFFFFFFFFFFF)
    f_mhz = probe.center_frequency_mhz
    n_field = vols.field.shape[2:][::-1]
    n_coarse = vols.coarse.shape[2:][::-1]
    pc = _beam_points(beam, elevation=False).astype(np.float32)            # (1, Nr, Nt, 3), z = 0
    pts_c = torch.from_numpy(pc.reshape(-1, 3))
    pts_xy = pts_c[:, :2].contiguous()
    elev = torch.from_numpy((beam.nodes[:, None] * beam.sigma_e[None, :]).astype(np.float32))[:, :, None, None]
    w = torch.from_numpy(beam.weights.astype(np.float32))                  # (Ne, Nr)
    nr, nt = len(beam.r), len(beam.theta)
    # in-plane PSF transfer functions (FFT along r, then along theta with a per-depth width)
    fr = torch.fft.fftfreq(nr)[:, None]
    sa, sl = psf_sigmas(probe, geom, beam.r - geom.r_min)
    s_ax = sa / beam.dr
    h_ax = torch.exp(-2 * math.pi ** 2 * s_ax ** 2 * fr ** 2)
    ft = torch.fft.fftfreq(nt)[None, :]
    s_lat = torch.from_numpy((sl / beam.r / beam.dtheta).astype(np.float32))[:, None]
    h_lat = torch.exp(-2 * math.pi ** 2 * s_lat ** 2 * ft ** 2)
    depth_cm = torch.from_numpy(((beam.r - geom.r_min).clip(0) / 10).astype(np.float32))[:, None]
    tgc = torch.exp(2 * _DB * f_mhz * probe.tgc_db_per_cm_mhz * depth_cm)
    # scan conversion: pixel (r, theta) -> beam grid coordinates
    pr, pt = geom.pixel_polar()
    gx = (pt - beam.theta[0]) / (beam.theta[-1] - beam.theta[0]) * 2 - 1
    gy = (pr - beam.r[0]) / (beam.r[-1] - beam.r[0]) * 2 - 1
    sc_grid = torch.from_numpy(np.stack([gx, gy], -1).astype(np.float32))[None]
    fan = torch.from_numpy(geom.field_mask())
    ref = None
    dr_cm = beam.dr / 10
    T = len(probe_poses)
    frames = np.zeros((T, geom.height, geom.width), np.uint8)
    env_all = np.zeros((T, nr, nt), np.float32) if keep_envelope else None
    for i in range(T):
        a, b = _to_grid(probe_poses[i], vols.field_origin, vols.field_step, n_field)
        g = (torch.addmm(b, pts_xy, a[:2]).view(1, nr, nt, 3) + elev * a[2]).unsqueeze(0)  # (1, Ne, Nr, Nt, 3)
        smp = F.grid_sample(vols.field, g, mode="bilinear", padding_mode="zeros", align_corners=True)[0]
        s = torch.complex(*torch.einsum("cenm,en->cnm", smp, w))             # (Nr, Nt)
        s = torch.fft.ifft(torch.fft.fft(s, dim=0) * h_ax, dim=0)
        s = torch.fft.ifft(torch.fft.fft(s, dim=1) * h_lat, dim=1)
        a, b = _to_grid(probe_poses[i], vols.coarse_origin, vols.coarse_step, n_coarse)
        gc = torch.addmm(b, pts_c, a).view(1, 1, nr, nt, 3)
        cs = F.grid_sample(vols.coarse, gc, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0]
        echo, att = cs[0], cs[1]
        if ref is None:
            ref = float(torch.sqrt((s.abs() ** 2).mean() / (echo ** 2).mean().clamp_min(1e-12)))
        # round-trip attenuation integrated from the surface
        inside = torch.from_numpy((beam.r >= geom.r_min).astype(np.float32))[:, None]
        loss = torch.cumsum(att * inside, dim=0) * dr_cm
        s = s * torch.exp(-2 * _DB * f_mhz * loss)
        if noise:
            nl = ref * 10 ** (probe.noise_db / 20) / math.sqrt(2)
            s = s + nl * torch.complex(torch.randn(nr, nt, generator=gen), torch.randn(nr, nt, generator=gen))
        env = s.abs() * tgc
        if env_all is not None:
            env_all[i] = env.numpy()
        db = 20 * torch.log10(env / ref + 1e-6) + probe.gain_db - 0.57 * probe.dynamic_range_db
        img = ((db + probe.dynamic_range_db) / probe.dynamic_range_db).clamp(0, 1)
        out = F.grid_sample(img[None, None], sc_grid, mode="bilinear", padding_mode="zeros", align_corners=True)[0, 0]
        frames[i] = (out * fan * 255 + 0.5).to(torch.uint8).numpy()
        if progress is not None:
            progress(i + 1, T)
    return Rendered(frames=frames, envelope=env_all)
