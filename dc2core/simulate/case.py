"""One simulated case: phantom + probe + sweep -> a tracked :class:`~dc2core.sweep.Sweep` with masks."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DC2Error
from ..sweep import Sweep
from .motion import SweepPlan, plan_styled_sweep, plan_sweep, styled_sweep_poses, sweep_poses
from .phantom import Phantom, Rectum, sample_phantom
from .probe import FanGeometry, ProbeConfig, fan_geometry, sample_probe
from .render import beam_grid, build_volumes, field_spacing, render_frames

MAX_FRAMES = 2000


def _check(n_frames, height, width):
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or not 1 <= n_frames <= MAX_FRAMES:
        raise DC2Error(f"n_frames must be a whole number in [1, {MAX_FRAMES}], got {n_frames!r}")
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 16 <= v <= 4096:
            raise DC2Error(f"{name} must be a whole number of pixels in [16, 4096], got {v!r}")


def frame_masks(phantom: Phantom, frame_to_world: np.ndarray, geom, field: np.ndarray) -> np.ndarray:
    """(T, H, W) uint8: 1 where a pixel centre (inside the fan) lies inside the gland.

    Exact at every pixel (the phantom's own inside test); only the pixels of the disc
    where the frame's plane cuts the gland's bounding sphere are tested.
    """
    s = geom.spacing[0]
    h, w = field.shape
    rad = phantom.bounding_radius()
    out = np.zeros((len(frame_to_world), h, w), np.uint8)
    for i, f in enumerate(frame_to_world):
        c = np.linalg.inv(f) @ np.append(phantom.center, 1.0)      # gland centre in the image frame
        if abs(c[2]) >= rad:
            continue
        rr = np.sqrt(rad * rad - c[2] ** 2)
        j0, j1 = max(int(np.floor((c[0] - rr) / s)), 0), min(int(np.ceil((c[0] + rr) / s)) + 1, w)
        i0, i1 = max(int(np.floor((c[1] - rr) / s)), 0), min(int(np.ceil((c[1] + rr) / s)) + 1, h)
        if j0 >= j1 or i0 >= i1:
            continue
        ii, jj = np.mgrid[i0:i1, j0:j1]
        sub = field[i0:i1, j0:j1]
        pts = np.stack([jj[sub] * s, ii[sub] * s, np.zeros(int(sub.sum()))], axis=1)
        m = np.zeros(sub.shape, np.uint8)
        m[sub] = phantom.prostate_inside(pts @ f[:3, :3].T + f[:3, 3])
        out[i, i0:i1, j0:j1] = m
    return out


@dataclass(frozen=True)
class CasePlan:
    """Everything drawn for a case before rendering (cheap: no scatterers)."""

    seed: int
    patient_seed: int
    probe: ProbeConfig
    phantom: Phantom
    geom: FanGeometry
    sweep: SweepPlan
    rectum: Rectum
    probe_poses: np.ndarray      # (T, 4, 4) probe_to_world, mm

    @property
    def frame_to_world(self) -> np.ndarray:
        return self.probe_poses @ self.geom.image_to_probe


def probe_for_seed(seed: int, *, height: int = 480, width: int = 640) -> ProbeConfig:
    """The probe settings ``simulate_sweep(seed)`` draws when given no probe (own random stream)."""
    return sample_probe(np.random.default_rng([int(seed), 0x9B0E]), height=height, width=width)


def probe_for_family(family: str, seed: int, *, height: int = 480, width: int = 640) -> ProbeConfig:
    """The settings of probe family ``family`` for case ``seed`` (its per-exam settings drawn
    from their own random stream, so a family never changes what other cases draw)."""
    from .probe import probe_family

    return probe_family(family).probe(np.random.default_rng([int(seed), 0x9B0E, 0xFA]), height=height, width=width)


def plan_case(seed: int, n_frames: int, *, probe: ProbeConfig | None = None, height: int = 480, width: int = 640,
              patient_seed: int | None = None, phantom: Phantom | None = None, motion: str | None = None,
              reversals: int | None = None) -> CasePlan:
    """Draw the probe settings, patient and sweep of a case (see :func:`simulate_sweep`).

    ``motion`` (a :data:`~.motion.MOTION_KINDS` name) and ``reversals`` (long reversals) are
    opt-in: left None, the sweep is drawn exactly as before they existed."""
    _check(n_frames, height, width)
    seed = int(seed)
    rng = np.random.default_rng([seed, 0x5EE9])
    if probe is None:
        probe = probe_for_seed(seed, height=height, width=width)
    elif not isinstance(probe, ProbeConfig):
        raise DC2Error(f"probe must be a ProbeConfig or None, got {type(probe).__name__}")
    probe = probe.with_overrides({"height": height, "width": width})
    pseed = seed if patient_seed is None else int(patient_seed)
    ph = phantom if phantom is not None else sample_phantom(pseed)
    geom = fan_geometry(probe)
    if motion is None and reversals is None:
        sweep = plan_sweep(rng, n_frames, center_y=float(ph.center[1]), half_length=float(ph.axes[2] * 1.1),
                           probe_radius=probe.radius_mm)
    else:
        if reversals is not None and (isinstance(reversals, bool) or not isinstance(reversals, (int, np.integer))
                                      or not 0 <= reversals <= 5):
            raise DC2Error(f"reversals must be a whole number in [0, 5], got {reversals!r}")
        sweep = plan_styled_sweep(rng, n_frames, kind=motion or "freehand", long_reversals=int(reversals or 0),
                                  center_y=float(ph.center[1]), half_length=float(ph.axes[2] * 1.1),
                                  probe_radius=probe.radius_mm, half_angle_deg=probe.fan_angle_deg / 2)
    rectum = Rectum(probe_radius=probe.radius_mm, pivot_mm=sweep.pivot_mm, wall_mm=ph.wall_mm)
    if type(sweep) is SweepPlan:  # the default kind: its own draws, unchanged
        poses = sweep_poses(rng, sweep, n_frames, probe.radius_mm)
    else:
        poses = styled_sweep_poses(rng, sweep, n_frames, probe.radius_mm)
    # centre the sweep on the gland's elevation (a tilt about the pivot: the rectum is unchanged)
    poses = _shift_z(poses, float(ph.center[2]), sweep.pivot_mm + probe.radius_mm)
    return CasePlan(seed=seed, patient_seed=pseed, probe=probe, phantom=ph, geom=geom, sweep=sweep, rectum=rectum,
                    probe_poses=poses)


def simulate_sweep(seed: int, *, n_frames: int = 100, probe: ProbeConfig | None = None, height: int = 480,
                   width: int = 640, patient_seed: int | None = None, name: str | None = None,
                   phantom: Phantom | None = None, homogeneous: bool = False, noise: bool = True,
                   keep_envelope: bool = False, poses: np.ndarray | None = None, motion: str | None = None,
                   reversals: int | None = None, appearance=None, progress=None) -> Sweep:
    """Simulate one tracked transrectal sweep with prostate masks; deterministic for ``seed``.

    Args:
        seed: drives the probe settings (when ``probe`` is None), the sweep and the speckle.
        n_frames: frames T (1-2000).
        probe: imaging settings; None draws them from :data:`~.probe.PROBE_RANGES`. Its
            ``height``/``width`` are replaced by the arguments.
        height, width: frame size in pixels.
        patient_seed: the synthetic patient (phantom and scatterers); default ``seed``.
        name: case name (default ``sim{seed}``).
        phantom: use this patient instead of drawing one from ``patient_seed``.
        homogeneous: replace the anatomy by one uniform fully-developed-speckle tissue
            (for measurements of speckle statistics); masks are then empty.
        noise: add electronic noise.
        keep_envelope: keep the (T, Nr, Nt) envelope (after TGC, before log compression)
            in ``meta["envelope"]`` with the beam grid in ``meta["beam"]`` (measurements).
        poses: (T, 4, 4) probe_to_world to use instead of a drawn sweep (measurements).
        motion: sweep kind, one of :data:`~.motion.MOTION_KINDS` (opt-in; None = the freehand
            sweep exactly as before kinds existed).
        reversals: long reversals (0-5; opt-in, None = none and the default sweep).
        appearance: a :data:`~.appearance.APPEARANCE_FAMILIES` name (the case draws its look
            from it on its own stream) or an :class:`~.appearance.Appearance` (opt-in; None and
            ``"classic"`` = the default look, bit for bit). Recorded in ``meta["appearance"]``.
        progress: optional ``callback(done, total)``.

    Returns:
        Sweep: frames (T, H, W) uint8, spacing (s, s) mm, poses (T, 4, 4) frame_to_world mm,
        masks (T, H, W) uint8 (1 = prostate), field (H, W) bool fan, meta with
        ``patient_id``, ``prostate_cc``, ``seed``, ``patient_seed``, ``probe`` (settings),
        ``sweep`` (motion parameters), ``image_to_probe`` (4x4) and ``simulator``.
    """
    plan = plan_case(seed, n_frames, probe=probe, height=height, width=width, patient_seed=patient_seed,
                     phantom=phantom, motion=motion, reversals=reversals)
    seed, probe, ph, geom, pseed, rectum = plan.seed, plan.probe, plan.phantom, plan.geom, plan.patient_seed, plan.rectum
    probe_poses = plan.probe_poses
    if poses is not None:
        probe_poses = np.asarray(poses, dtype=np.float64)
        if probe_poses.shape != (n_frames, 4, 4):
            raise DC2Error(f"poses must be ({n_frames}, 4, 4), got {probe_poses.shape}")
    plan = plan.sweep
    from .appearance import add_calcifications, appearance_for_case

    look = appearance_for_case(appearance, seed)
    if look is not None:
        ph = add_calcifications(ph, look, pseed)
    beam = beam_grid(probe, geom, look)
    vols = build_volumes(ph, rectum, probe, beam, probe_poses, seed=pseed * 1_000_003 + 11,
                         spacing=field_spacing(geom), homogeneous=homogeneous, appearance=look)
    rendered = render_frames(vols, beam, probe, geom, probe_poses, seed, noise=noise, keep_envelope=keep_envelope,
                             progress=progress, appearance=look)
    frame_to_world = probe_poses @ geom.image_to_probe
    field = geom.field_mask()
    masks = np.zeros_like(rendered.frames) if homogeneous else frame_masks(ph, frame_to_world, geom, field)
    meta = {
        "patient_id": ph.patient_id, "prostate_cc": round(float(ph.volume_cc), 3), "seed": seed,
        "patient_seed": pseed, "probe": probe.to_dict(), "sweep": plan.to_dict(),
        "image_to_probe": geom.image_to_probe.tolist(), "simulator": "dc2core.simulate (speckle-field engine)",
        "frame_rate_hz": plan.frame_rate_hz,
    }
    if appearance is not None:
        meta["appearance"] = look.to_dict() if look is not None else {"family": "classic"}
    if keep_envelope:
        meta["envelope"] = rendered.envelope
        meta["beam"] = beam
    ts = np.arange(n_frames) / plan.frame_rate_hz
    return Sweep(frames=rendered.frames, spacing=geom.spacing, poses=frame_to_world, masks=masks, field=field,
                 timestamps=ts, name=name or f"sim{seed}", meta=meta)


def _shift_z(probe_poses: np.ndarray, z: float, lever: float) -> np.ndarray:
    """Tilt the whole sweep about the pivot so its middle looks at elevation ``z``."""
    from ..geometry import params_to_matrix

    ang = np.degrees(np.arctan2(z, lever + 20.0))
    pivot = np.eye(4)
    pivot[1, 3] = -lever
    m = pivot @ params_to_matrix([0, 0, 0, ang, 0, 0]) @ np.linalg.inv(pivot)
    return m @ probe_poses
