"""Training augmentation for ultrasound frames: parameters sampled apart from their application.

Global variations: a left-right (lateral) flip, a small zoom and shift of the anatomy, overall
gain, a linear gain ramp with depth (TGC), a gamma change and a little additive noise. No depth
(up-down) flip: the probe face is always at the top of the frame. Opt-in (``p_blur``, off by
default): an anisotropic Gaussian blur of the frames, wider laterally than axially, as a probe of
lower frequency or a wider beam than the training ones would give (coarser speckle, softer edges);
the bundled (sixth) segmentation model was trained with ``p_blur = 0.5`` (docs/segmentation.md).
Opt-in (``p_cut``, off by default): a *field cut*, the frame and the mask set to 0 beyond an arc
about a sector apex above the frame, crossing the gland between its middle and just below its
deepest point: an imaging depth too shallow for the gland, which the simulator's training sweeps
(45-75 mm deep) never show, so the network learns that a gland may run out of the image.

Label-conditioned variations (after SynthSeg, Billot et al. 2023: drawing each label's intensity
at random teaches shape and boundaries rather than brightness), using the true mask, which
training knows:

- *gland contrast*: the intensity inside a soft-edged copy of the mask (Gaussian, ``edge_px``)
  times a log-uniform factor in ``contrast`` (darker or brighter than the surroundings);
- *capsule rim attenuation*: the band just outside the mask boundary (``rim_px`` wide) pulled
  towards the local background beyond it, by a uniform strength in [0, 1]: each 1-pixel shell
  of the band is scaled so that its local mean (Gaussian, ``background_px``) moves that fraction
  of the way to the background's (1: they are equal; the speckle inside the shell is kept).

The same parameters (and the same mask, the centre frame's) apply to every neighbour channel of
a sample, so their temporal relation stays. A part switched off draws nothing from the generator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AugmentConfig:
    flip_lr: float = 0.5          # probability of a lateral flip
    p_affine: float = 0.7         # probability of a zoom + shift
    zoom: float = 0.20            # zoom factor in [1 - zoom, 1 + zoom] (0.10 before the fourth bundled model)
    shift: float = 0.15           # shift as a fraction of the half-width, each axis (0.08 before)
    gain_sd: float = 0.25         # log-gain standard deviation
    ramp: float = 1.0             # gain ramp with depth in [1 - ramp/2, 1 + ramp/2] over the frame (0.5 before)
    gamma: float = 0.3            # log-gamma in [-gamma, gamma]
    noise: float = 0.05           # additive noise sd up to this (normalised intensity)
    gland_contrast: bool = True   # label-conditioned: scale the intensity inside the (soft) mask
    p_contrast: float = 0.6       # probability of a gland contrast change
    contrast: tuple[float, float] = (0.5, 1.6)  # its factor, log-uniform in this range
    edge_px: float = 1.5          # Gaussian sigma of the soft mask edge, pixels (of the S x S input)
    rim_attenuation: bool = False  # label-conditioned: pull the capsule rim towards the background (off:
    #                               measured to move the predicted boundary outwards, docs/segmentation.md)
    p_rim: float = 0.5            # probability of a rim attenuation
    texture_contrast: bool = True  # label-conditioned, texture models only: scale the texture channel
    #                               inside the (soft) mask, so the gland is not learnt as "the steadier tissue"
    p_texture_contrast: float = 0.6
    texture_factor: tuple[float, float] = (0.5, 2.0)  # its factor, log-uniform in this range
    p_blur: float = 0.0           # probability of a resolution blur (0: off, the bundled model's recipe)
    blur_px: tuple[float, float] = (0.5, 2.0)  # its lateral sigma, uniform in this range (pixels of the S x S
    #                               input); the axial sigma is a uniform fraction (0-1) of it
    p_cut: float = 0.0            # probability of a field cut (0: off, the bundled model's recipe)
    cut_apex: tuple[float, float] = (0.25, 1.0)  # the arc's apex above the frame's top, fractions of the
    #                               frame, uniform in this range (a sector's apex; larger: flatter arcs)
    rim_px: int = 3               # the rim: this many pixels outside the mask boundary
    background_px: float = 4.0    # Gaussian sigma of the local background (and rim) means, pixels

    def __post_init__(self) -> None:
        if not 0 <= self.p_cut <= 1 or not 0 <= self.cut_apex[0] <= self.cut_apex[1]:
            raise ValueError(f"need 0 <= p_cut <= 1 and 0 <= cut_apex[0] <= cut_apex[1]; got p_cut {self.p_cut}, "
                             f"cut_apex {self.cut_apex}")
        if not 0 <= self.zoom < 1 or not 0 <= self.shift <= 1 or not 0 <= self.ramp < 2:
            raise ValueError(f"need 0 <= zoom < 1, 0 <= shift <= 1 and 0 <= ramp < 2 (a gain that stays positive); "
                             f"got zoom {self.zoom}, shift {self.shift}, ramp {self.ramp}")
        for name in ("contrast", "texture_factor", "blur_px"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be a range 0 < low <= high, got {getattr(self, name)}")
        for name in ("p_contrast", "p_rim", "p_texture_contrast", "p_blur"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.rim_px < 1 or not self.edge_px > 0 or not self.background_px > 0:
            raise ValueError(f"need rim_px >= 1, edge_px > 0, background_px > 0; got {self.rim_px}, "
                             f"{self.edge_px}, {self.background_px}")


def sample_augment(cfg: AugmentConfig, batch: int, generator, *, texture: bool = False) -> dict:
    """Random parameters for ``batch`` samples, drawn from a ``torch.Generator``.

    The global parameters are drawn first, in a fixed order; then, for each label-conditioned
    part that is on, its own draws (a part that is off draws nothing and leaves a neutral value).
    ``texture``: the model has a texture channel; only then is its contrast drawn (after the
    others, before the opt-in blur's draws, which come last).
    """
    import torch

    u = lambda *s: torch.rand(*s, generator=generator)  # noqa: E731
    n = lambda *s: torch.randn(*s, generator=generator)  # noqa: E731
    affine = u(batch) < cfg.p_affine
    out = {
        "flip": u(batch) < cfg.flip_lr,
        "zoom": torch.where(affine, 1 + cfg.zoom * (2 * u(batch) - 1), torch.ones(batch)),
        "shift": torch.where(affine[:, None], cfg.shift * (2 * u(batch, 2) - 1), torch.zeros(batch, 2)),
        "gain": torch.exp(cfg.gain_sd * n(batch)),
        "ramp": cfg.ramp * (2 * u(batch) - 1),
        "gamma": torch.exp(cfg.gamma * (2 * u(batch) - 1)),
        "noise": cfg.noise * u(batch),
        "seed": int(torch.randint(0, 2**31 - 1, (1,), generator=generator)),
        "contrast": torch.ones(batch),
        "rim": torch.zeros(batch),
    }
    if cfg.gland_contrast:
        lo, hi = math.log(cfg.contrast[0]), math.log(cfg.contrast[1])
        on = u(batch) < cfg.p_contrast
        out["contrast"] = torch.where(on, torch.exp(lo + (hi - lo) * u(batch)), torch.ones(batch))
    if cfg.rim_attenuation:
        on = u(batch) < cfg.p_rim
        out["rim"] = torch.where(on, u(batch), torch.zeros(batch))
    out["texture_contrast"] = torch.ones(batch)
    if texture and cfg.texture_contrast:
        lo, hi = math.log(cfg.texture_factor[0]), math.log(cfg.texture_factor[1])
        on = u(batch) < cfg.p_texture_contrast
        out["texture_contrast"] = torch.where(on, torch.exp(lo + (hi - lo) * u(batch)), torch.ones(batch))
    out["blur"] = torch.zeros(batch, 2)  # (lateral, axial) sigma in pixels; 0: none
    if cfg.p_blur > 0:  # drawn last, so every other part replays as without it
        on = u(batch) < cfg.p_blur
        lateral = cfg.blur_px[0] + (cfg.blur_px[1] - cfg.blur_px[0]) * u(batch)
        out["blur"] = torch.where(on[:, None], torch.stack([lateral, lateral * u(batch)], 1), torch.zeros(batch, 2))
    out["cut"] = torch.zeros(batch, 3)  # (on, where it crosses the gland, apex height); 0: none
    if cfg.p_cut > 0:  # drawn after the blur's, so every other part replays as without it
        on = (u(batch) < cfg.p_cut).float()
        apex = cfg.cut_apex[0] + (cfg.cut_apex[1] - cfg.cut_apex[0]) * u(batch)
        out["cut"] = torch.stack([on, u(batch), apex], 1)
    out["edge_px"], out["rim_px"], out["background_px"] = float(cfg.edge_px), int(cfg.rim_px), float(cfg.background_px)
    return out


def field_cut(x, y, cut):
    """x (B, C, S, S), y (B, 1, S, S) with 0 beyond an arc where ``cut[:, 0]`` is on: the arc's
    centre lies ``cut[:, 2] S`` above the frame's top, mid-width, and it crosses the centre column
    at the row ``cut[:, 1]`` of the way from the gland's middle row to 2 pixels below its deepest
    (where the mask is empty: of the way from the frame's middle row to its bottom)."""
    import torch

    b, _, s, _ = x.shape
    rows = torch.arange(s, dtype=x.dtype)[:, None]
    cols = torch.arange(s, dtype=x.dtype)[None, :]
    x, y = x.clone(), y.clone()
    for i in torch.nonzero(cut[:, 0] > 0).flatten().tolist():
        hit = torch.nonzero(y[i, 0].amax(dim=1) > 0).flatten()
        if hit.numel():
            mid, deep = float(hit.float().mean()), float(hit.max()) + 2.0
        else:
            mid, deep = s / 2, float(s)
        row = mid + float(cut[i, 1]) * (deep - mid)
        apex = float(cut[i, 2]) * s
        beyond = torch.hypot(rows + apex, cols - (s - 1) / 2) > row + apex
        x[i][:, beyond] = 0
        y[i][:, beyond] = 0
    return x, y


def apply_augment(x, y, params: dict, *, clip: float, texture: bool = False):
    """Apply ``params`` to x (B, C, S, S) normalised frames and y (B, 1, S, S) float masks.

    ``texture``: x's last channel is a :func:`.frames.texture_map` (a model with ``texture_mm``).
    It is flipped, zoomed and shifted with the frames, scaled inside the soft mask by
    ``texture_contrast`` (drawn by ``sample_augment(..., texture=True)``), and scaled by the gamma
    (the spread of the gray level's log under ``I ** gamma``). Gain, depth ramp, gland contrast
    and noise leave it as it is: the first three multiply the gray level, which shifts its log and
    leaves the local spread (nearly) unchanged, and the noise is below the smoothing.
    """
    import torch
    import torch.nn.functional as F

    b, c, s, _ = x.shape
    flip = params["flip"]
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    y = torch.where(flip[:, None, None, None], y.flip(-1), y)
    zoom, shift = params["zoom"], params["shift"]
    if bool((zoom != 1).any() or (shift != 0).any()):
        theta = torch.zeros(b, 2, 3)
        theta[:, 0, 0] = 1 / zoom
        theta[:, 1, 1] = 1 / zoom
        theta[:, :, 2] = shift
        grid = F.affine_grid(theta, (b, c, s, s), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        y = (F.grid_sample(y, grid, mode="bilinear", padding_mode="zeros", align_corners=False) >= 0.5).float()
    if texture:
        tex = x[:, -1:]
        x = x[:, :-1]
    x = label_intensity(x, y, params)
    blur = params.get("blur")
    if blur is not None and bool((blur > 0).any()):  # the echo's contrast first, then the beam that images it
        x = x.clone()
        for i in torch.nonzero((blur > 0).any(1)).flatten().tolist():
            x[i] = gaussian_blur(x[i], float(blur[i, 1]), float(blur[i, 0]))
    depth = (torch.arange(s, dtype=x.dtype) / max(s - 1, 1) - 0.5)[None, None, :, None]
    x = x * params["gain"][:, None, None, None] * (1 + params["ramp"][:, None, None, None] * depth)
    x = x.clamp(0, clip)
    x = clip * (x / clip) ** params["gamma"][:, None, None, None]
    g = torch.Generator().manual_seed(params["seed"])
    x = x + params["noise"][:, None, None, None] * torch.randn(x.shape, generator=g)
    x = x.clamp(0, clip)
    if texture:
        tc = params.get("texture_contrast")
        if tc is not None and bool((tc != 1).any()):
            tex = label_intensity(tex, y, {"contrast": tc, "edge_px": params["edge_px"]})
        x = torch.cat([x, (tex * params["gamma"][:, None, None, None]).clamp(0, clip)], dim=1)
    cut = params.get("cut")
    if cut is not None and bool((cut[:, 0] > 0).any()):  # last: nothing is imaged beyond the field
        x, y = field_cut(x, y, cut)
    return x, y


def label_intensity(x, y, params: dict):
    """The label-conditioned part: rim attenuation, then gland contrast (both no-ops when neutral).

    x (B, C, S, S), y (B, 1, S, S) in {0, 1}, already flipped / moved together. Samples whose
    ``rim`` is 0 and ``contrast`` 1, or whose mask is empty, come back unchanged. The rim's gain
    map is computed on the centre channel and applied to every channel.
    """
    import torch

    rim = params.get("rim", torch.zeros(x.shape[0]))
    contrast = params.get("contrast", torch.ones(x.shape[0]))
    some = y.flatten(1).amax(1) > 0
    idx = torch.nonzero(((rim > 0) | (contrast != 1)) & some).flatten()
    if len(idx) == 0:
        return x
    sd = signed_distance(y[idx])
    xs = x[idx]                                                    # a copy (advanced indexing)
    on = torch.nonzero(rim[idx] > 0).flatten()
    if len(on):
        c = x.shape[1] // 2
        gain = rim_gain(xs[on, c: c + 1], sd[on], int(params["rim_px"]), float(params["background_px"]))
        xs[on] = xs[on] * (1 + rim[idx[on], None, None, None] * gain)
    soft = 0.5 * torch.erfc(sd / (float(params["edge_px"]) * math.sqrt(2)))   # a blurred mask's profile
    xs = xs * (1 + (contrast[idx, None, None, None] - 1) * soft)
    x = x.clone()
    x[idx] = xs
    return x


def signed_distance(y):
    """(B, 1, S, S) non-empty {0, 1} masks -> distance (pixels) of every pixel centre from the mask
    boundary, which lies half a pixel outside the mask's edge pixels: positive outside, negative inside."""
    import numpy as np
    import torch
    from scipy.ndimage import distance_transform_edt

    m = y[:, 0].numpy() > 0.5
    out = np.empty(m.shape, dtype=np.float32)
    for i, mi in enumerate(m):
        d_out = distance_transform_edt(~mi) if not mi.all() else np.zeros(mi.shape)
        d_in = distance_transform_edt(mi) if not mi.all() else np.full(mi.shape, float(max(mi.shape)))
        out[i] = np.where(mi, 0.5 - d_in, d_out - 0.5)
    return torch.from_numpy(out)[:, None]


def rim_gain(x, sd, n: int, sigma: float):
    """(B, 1, S, S) relative gain that brings each 1-pixel shell 1..n px outside the mask (``sd``:
    :func:`signed_distance`) to the local mean (Gaussian, ``sigma`` px) of the background n..2n+2 px
    out; x is one channel, 0 outside the imaging field."""
    import torch

    eps = 1e-6
    valid = (x > 0).to(x.dtype)
    d = sd + 0.5                                                   # the outside pixels' distance to the mask
    far = ((d > n) & (d <= 2 * n + 2)).to(x.dtype) * valid
    shells = (torch.ceil(d) == torch.arange(1, n + 1, dtype=x.dtype)[None, :, None, None]).to(x.dtype)
    sm = gaussian_blur(torch.cat([far, x * far, shells * valid, x * shells], dim=1), sigma)   # local sums
    w_far, bg = sm[:, :1], sm[:, 1:2] / (sm[:, :1] + eps)          # the background's local mean
    w, local = sm[:, 2:2 + n], sm[:, 2 + n:] / (sm[:, 2:2 + n] + eps)
    ok = (w_far > 1e-3) & (w > 1e-3) & (local > eps)
    ratio = torch.where(ok, bg / (local + eps) - 1, torch.zeros_like(local))
    return (shells * ratio).sum(1, keepdim=True)


def gaussian_blur(x, sigma: float, sigma_w: float | None = None):
    """(..., H, W) blurred by a Gaussian of ``sigma`` pixels (``sigma_w`` along W when given, else
    the same) truncated at 3 sigma, zero padding (a separable convolution, done as two matrix
    products: much faster here on the CPU). A sigma <= 0 leaves that axis as it is."""
    import torch

    sigma_w = sigma if sigma_w is None else sigma_w
    if sigma <= 0 and sigma_w <= 0:
        return x

    def band(n, sg):
        if sg <= 0:
            return torch.eye(n, dtype=x.dtype)
        r = max(1, int(math.ceil(3 * sg)))
        d = torch.arange(n, dtype=x.dtype)
        d = d[:, None] - d[None, :]
        k = torch.exp(-0.5 * (d / sg) ** 2) * (d.abs() <= r)
        return k / torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype) / sg) ** 2).sum()

    return band(x.shape[-2], sigma) @ x @ band(x.shape[-1], sigma_w).T
