"""The reconstruction chain in one call: sweep in; volume, segmentation, trajectory, report out.

    read_sweep -> estimator.predict (sensorless) or the sweep's tracking (tracked)
    -> integrate (frame_to_world) -> compound (volume) -> segmentation on the same grid
    -> evaluate (when a sensorless input carries tracking) -> write (report.json last)

:func:`reconstruct` (``dc2 reconstruct``, ``dc2 batch``, the demo, the Slicer module) and
:func:`compound_sweep` (``dc2 compound``) share every stage but the trajectory, one
:class:`dc2core.options.Options` (so one set of defaults), one report schema and one writer
(:mod:`dc2core.report`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DC2Error
from .options import Options
from .progress import Progress
from .sweep import Sweep

__all__ = ["Reconstruction", "reconstruct", "compound_sweep"]


@dataclass
class Reconstruction:
    """What :func:`reconstruct` and :func:`compound_sweep` return.

    Attributes:
        volume: the compounded :class:`~dc2core.compounding.Volume` (image, coverage, grid).
        segmentation: (nz, ny, nx) uint8 labelmap on ``volume.grid`` (1 = prostate), or None.
        poses: (T, 4, 4) frame_to_world used (estimated, or the tracking), mm.
        motion: (T-1, 6) estimated inter-frame motion [mm, deg]; None for a tracked reconstruction.
        report: JSON-serialisable summary (what ``report.json`` holds, see :mod:`dc2core.report`).
        out_dir: where the outputs were written, or None.
        files: {role: file name} of the written outputs.
        estimate: the estimator's full :class:`~dc2core.estimators.MotionEstimate` (sensorless only).
        uncertainty: the trajectory's :class:`~dc2core.uncertainty.TrajectoryUncertainty`, when the
            estimator has a calibrated drift model (sensorless only).
    """

    volume: Any
    segmentation: np.ndarray | None
    poses: np.ndarray
    motion: np.ndarray | None
    report: dict
    out_dir: Path | None = None
    files: dict = field(default_factory=dict)
    estimate: Any = None
    uncertainty: Any = None

    def surface(self):
        """The segmentation's closed surface as a ``vtkPolyData`` in world mm (LPS), the mesh written
        as ``prostate_surface.vtk`` (:func:`dc2core.surface.segmentation_surface`); None when there is
        no segmentation, or it is empty. Computed on each call, with or without ``out_dir``."""
        if self.segmentation is None:
            return None
        from .surface import segmentation_surface

        return segmentation_surface(self.segmentation, self.volume.grid)


class _Clock:
    """Named stage timings (s) for ``report["timings_s"]``."""

    def __init__(self):
        self.t_start = time.perf_counter()
        self.timings: dict[str, float] = {}

    def stage(self, name: str, t0: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    def total(self) -> dict:
        self.timings["total"] = time.perf_counter() - self.t_start
        return self.timings


def _options(options: Options | None, overrides: dict) -> Options:
    opts = options if options is not None else Options()
    if not isinstance(opts, Options):
        raise DC2Error(f"options must be a dc2core.options.Options, got {type(opts).__name__}")
    return opts.with_(**overrides) if overrides else opts


def _as_sweep(sweep_or_path, masks, opts: Options, *, tracking: str, poses_csv=None, all_images: bool = False):
    """The sweep (metric spacing checked, its imaging field attached), its tracked frames (the
    sweep itself, a subset of it, or None) and the volume's CompoundConfig; ``masks``: "auto"
    (found beside the input), a path, an array, or None."""
    from .io import require_metric_spacing

    got = _read(sweep_or_path, masks, opts, tracking=tracking, poses_csv=poses_csv, all_images=all_images)
    # the tracked frames: the sweep itself, those whose tracking is valid (the sweep then holds every image), or None
    sweep, truth = got if isinstance(got, tuple) else (got, got if got.poses is not None else None)
    same = truth is sweep
    sweep = require_metric_spacing(sweep)
    base, field, notes = plus_settings_config(opts, sweep.shape)
    if field is not None:  # the PLUS user's clip rectangle / fan: exactly the pixels PLUS pastes
        sweep = sweep.with_(field=field)
    elif sweep.field is None:  # found once, so the network, the compounder and the segmentation agree
        from .field import detect_field

        sweep = sweep.with_(field=detect_field(sweep.frames, path=sweep.meta.get("source")))
    try:
        cfg = opts.compound_config(base)
    except ValueError as e:
        raise DC2Error(str(e)) from None
    if notes:
        sweep = sweep.with_(meta={**sweep.meta, "plus_settings_notes": notes})
    truth = sweep if same else None if truth is None else truth.with_(field=sweep.field)
    return sweep, truth, cfg


def plus_settings_config(opts: Options, shape):
    """A PLUS device set's VolumeReconstruction settings -> (CompoundConfig values, (H, W) field or
    None, notes on what is not applied). ``shape`` (H, W) of the frames, or None: check the file
    only (no field), as ``dc2 live`` does before it connects."""
    if not opts.plus_settings:
        return {}, None, []
    from .io.plus_settings import plus_imaging_field, read_plus_settings

    s = read_plus_settings(opts.plus_settings)
    if s["compounding"] not in ("mean", "max"):
        raise DC2Error(f"CompoundingMode {s['compounding'].upper()} is not supported (DC2 compounds by MEAN or "
                       "MAXIMUM); pass --compounding mean|max to override it", path=opts.plus_settings)
    # PLUS's grid: along the reference axes, tight around the pasted pixels; its hole filling is off
    # unless FillHoles is ON (DC2's small-gap filling stands in for PLUS's kernels then).
    base = {"interpolation": s["interpolation"], "compounding": s["compounding"], "oriented": False,
            "margin_mm": 0.0, "fill_holes_mm": 1.0 if s["fill_holes"] else 0.0}
    if s["output_spacing_mm"]:
        base["spacing_mm"] = tuple(s["output_spacing_mm"])
    clip = s["clip_rectangle_size_px"]
    clipped = (clip[0] > 0 and clip[1] > 0) or s["fan_angles_deg"]
    field = plus_imaging_field(s, shape) if clipped and shape is not None else None
    notes = [f"PLUS setting {name} is read but not applied by DC2" for name, on in (
        ("PixelRejectionThreshold", s["pixel_rejection_threshold"] is not None),
        ("SkipInterval", s["skip_interval"] > 1), ("EnableFanAnglesAutoDetect", s["fan_angles_auto_detect"]),
        ("OutputOrigin/OutputExtent", bool(s["output_origin_mm"] or s["output_extent_voxels"]))) if on]
    return base, field, notes


def _read(sweep_or_path, masks, opts: Options, *, tracking: str, poses_csv=None, all_images: bool = False):
    """The sweep; with ``all_images`` (sensorless work) and a file, (sweep, its tracked frames) as
    :func:`dc2core.io.read_all_images` gives them."""
    from .io import read_all_images, read_sweep

    if isinstance(sweep_or_path, Sweep):
        if opts.calibration or opts.reference or opts.transforms or opts.scene_image or opts.pixel_spacing:
            raise DC2Error("calibration, reference, transforms, scene_image and pixel_spacing apply to sweep files; a "
                           "Sweep already carries its geometry (give its spacing= instead)")
        sweep = sweep_or_path
        if "intensity" not in sweep.meta:  # 16-bit, signed or 0..1 float frames, as the readers map them
            from .io.read import to_bmode_scale

            sweep = to_bmode_scale(sweep)
        from .io.plus import PLAUSIBLE_DEPTH_MM

        depth = sweep.shape[0] * sweep.spacing[1]
        if not PLAUSIBLE_DEPTH_MM[0] <= depth <= PLAUSIBLE_DEPTH_MM[1]:  # spacing in metres, pixels, ...?
            note = (f"the Sweep's spacing ({sweep.spacing[0]:.4g} x {sweep.spacing[1]:.4g} mm per pixel) makes its "
                    f"{sweep.shape[0]} rows {depth:.4g} mm deep, outside {PLAUSIBLE_DEPTH_MM[0]:g}-"
                    f"{PLAUSIBLE_DEPTH_MM[1]:g} mm: check that spacing= is in millimetres per pixel")
            sweep = sweep.with_(meta={**sweep.meta, "read_warnings": [*sweep.meta.get("read_warnings", []), note]})
        if masks is None:
            return sweep.with_(masks=None)
        if isinstance(masks, str) and masks == "auto":
            return sweep
        if isinstance(masks, (str, Path)):
            return sweep.with_(masks=read_sweep(masks, masks=None).frames)
        return sweep.with_(masks=np.asarray(masks))
    if masks is not None and not isinstance(masks, (str, Path)):
        raise DC2Error("masks for a sweep file must be 'auto', a path or None (arrays go with a Sweep)")
    kw = read_kwargs(opts)
    if poses_csv is not None:
        kw["poses_csv"] = poses_csv
    return (read_all_images if all_images else read_sweep)(sweep_or_path, masks=masks, tracking=tracking, **kw)


def read_kwargs(opts: Options) -> dict:
    """The :func:`dc2core.io.read_sweep` keywords of ``opts``' input options (pixel spacing,
    calibration, PLUS reference, Slicer transform sequence and scene image, orientation sensor)."""
    kw = {"calibration": opts.calibration, "reference": opts.reference}
    for key, name in (("spacing", "pixel_spacing"), ("transforms", "transforms"), ("scene_image", "scene_image"),
                      ("orientation_sensor", "orientation_sensor")):
        if getattr(opts, name):
            kw[key] = getattr(opts, name)
    return kw


def _volume_and_segmentation(sweep, poses, opts: Options, cfg, clock: _Clock, progress):
    """The volume, and the segmentation on its grid. The segmentation network needs no
    trajectory: where a core is free it runs in a background thread while the volume is
    compounded, after the compiled kernels are loaded (so that loading does not compete with it
    for the GIL); its probabilities are posed on the grid afterwards. The caller's torch thread
    count is as it was afterwards (:func:`dc2core.runtime.caller_torch_threads`)."""
    from .runtime import caller_torch_threads

    with caller_torch_threads():
        return _volume_and_segmentation_now(sweep, poses, opts, cfg, clock, progress)


def _volume_and_segmentation_now(sweep, poses, opts: Options, cfg, clock: _Clock, progress):
    from .compounding import compound
    from .compounding.engine import warm_up
    from .runtime import freeze_imports
    from .segmentation.volume import spare_core, start_segmentation

    t0 = time.perf_counter()
    warm_up()
    freeze_imports("numba")  # numba's typing and lowering registries, now loaded
    clock.stage("compound", t0)
    t0 = time.perf_counter()
    pending = start_segmentation(sweep, mode=opts.segmentation, model=opts.segmentation_model, device=opts.device,
                                 background=spare_core(), progress=progress, zoom=opts.segmentation_zoom,
                                 mirror=opts.segmentation_mirror)
    started = time.perf_counter() - t0
    progress.stage("compound")
    t0 = time.perf_counter()
    volume = compound(sweep, poses, config=cfg, progress=progress)
    clock.stage("compound", t0)
    seg = pending.on_grid(poses, volume.grid, max_memory_gb=cfg.max_memory_gb, progress=progress)
    if seg.labelmap is not None:
        clock.timings["segmentation"] = started + seg.seconds  # the wall time it adds to the volume's
        if pending.background:
            clock.timings["segmentation_network_during_compound"] = pending.network_seconds
    if seg.note:
        progress.message(seg.note)
    return volume, seg


def _start_writing(out_dir, opts: Options, volume, seg, *, coverage: bool):
    """The output folder's writer with the images under way (None without ``out_dir``): they are
    compressed in two threads while the report is completed (:class:`dc2core.report.OutputWriter`)."""
    if out_dir is None:
        return None
    from .report import OutputWriter

    return OutputWriter.start(out_dir, volume, seg.labelmap, fmt=opts.fmt, overwrite=opts.overwrite,
                              coverage=coverage)


def _finish(rec: Reconstruction, sweep, out_dir, clock: _Clock, progress, writer, *, trajectory: bool) -> Reconstruction:
    """The trust verdict and timings, then the outputs through ``writer`` (from
    :func:`_start_writing`; None exactly when there is no ``out_dir``)."""
    from .trust import verdict

    try:
        rec.report["trust"] = verdict(rec.report)
        rec.report["timings_s"] = clock.total()
    except BaseException as e:
        if writer is not None:
            writer.abort(e)
        raise
    if writer is not None:
        progress.stage("write")
        rec.files = writer.finish(rec, sweep, trajectory=trajectory)
        rec.out_dir = Path(out_dir)
    progress.close()
    return rec


def _start(sweep_or_path, options, overrides, masks, out_dir, progress, *, tracking: str, why: str, poses_csv=None,
           all_images: bool = False):
    """What both commands do first: the options, an existing output refused before any work, and
    the sweep read (timed as "read"). Returns (options, sweep, its tracked frames (:func:`_as_sweep`),
    CompoundConfig, clock, progress)."""
    opts = _options(options, overrides)
    if out_dir is not None:
        from .io.outputs import check_output_dir

        check_output_dir(out_dir, overwrite=opts.overwrite)
    if isinstance(progress, str):  # a format name, as the CLI's --progress-format takes it
        try:
            progress = Progress(progress)
        except ValueError as e:
            raise DC2Error(str(e)) from None
    elif progress is not None and not all(callable(getattr(progress, m, None))
                                          for m in ("stage", "update", "message", "close")):
        raise DC2Error(f"progress must be a dc2core.progress.Progress (or a format name such as 'jsonl'), got "
                       f"{type(progress).__name__}")
    progress = progress or Progress("none")
    clock = _Clock()
    progress.stage("read")
    t0 = time.perf_counter()
    sweep, truth, cfg = _as_sweep(sweep_or_path, masks, opts, tracking=tracking, poses_csv=poses_csv,
                                  all_images=all_images)
    sweep.require_frames(2, why=why)
    clock.stage("read", t0)
    return opts, sweep, truth, cfg, clock, progress


def _read_warnings(sweep: Sweep, progress) -> None:
    """The reader's warnings on the sweep accepted (e.g. a Slicer transform sequence paired by guess);
    report.json's ``warnings`` hold them too."""
    for w in sweep.meta.get("read_warnings", []):
        progress.message(f"warning: {w}")


def sensor_sweep_angle(sweep: Sweep) -> tuple[float, tuple[int, int], str]:
    """The sweep angle an orientation sensor on the probe gives (``meta["orientation_sensor"]``,
    read with ``orientation_sensor=``): (degrees, (first, last) frame of the readings, a note).

    The angle between its first and last valid readings, ``angle(R_a^T R_b)``, does not depend on how
    the sensor is mounted on the probe: with ``R_image = R_sensor M``, ``R_image_a^T R_image_b`` is
    ``M^T (R_a^T R_b) M``, the same rotation seen from another frame. So it needs no sensor-to-image
    calibration. The readings' span is the first to the last frame with a valid reading.

    Raises:
        SweepError: fewer than two valid readings, or none near the sweep's ends (the first or last
            10 % of its frames).
    """
    from .errors import SweepError
    from .geometry import rotation_angle_deg

    o = sweep.meta["orientation_sensor"]
    good = np.flatnonzero(o["ok"])
    name, t = o["name"], sweep.n_frames
    if good.size < 2:
        raise SweepError(f"orientation sensor {name}: {good.size} frame(s) with a valid reading; the sweep angle needs "
                         "the first and last frames'", path=sweep.meta.get("source"))
    a, b = int(good[0]), int(good[-1])
    edge = max(1, int(np.ceil(0.1 * (t - 1))))
    if a > edge or b < t - 1 - edge:
        raise SweepError(f"orientation sensor {name}: its valid readings span frames {a}-{b} of 0-{t - 1}; the sweep "
                         "angle needs readings near the first and last frames (give --sweep-angle instead)",
                         path=sweep.meta.get("source"))
    r = o["rotations"]
    angle = rotation_angle_deg(r[a].T @ r[b])
    note = f"orientation sensor {name}: {angle:.2f} deg between the readings of frames {a} and {b}"
    return angle, (a, b), note


def estimate_trajectory(sweep: Sweep, estimator, *, anchor: str = "frame0", progress=None,
                        sweep_angle_deg: float | None = None, truth: Sweep | None = None,
                        angle_span: tuple[int, int] | None = None, angle_source: str = "--sweep-angle"):
    """Sensorless trajectory of ``sweep``: (poses (T, 4, 4) frame_to_world mm, MotionEstimate).

    The sweep's tracking (if any) is withheld from the estimator; with ``anchor="first-pose"`` it
    only places the first frame. With ``sweep_angle_deg`` the estimated tilt is scaled so that the
    sweep turns by that angle (:func:`with_sweep_angle`; between the frames ``angle_span``, all by
    default; ``angle_source`` names where the angle came from in its errors). ``truth``: the tracked frames of an
    untracked ``sweep`` (:func:`dc2core.io.read_all_images`); ``"first-pose"`` then places the
    first of them at its tracked pose.
    """
    from .evaluation import tracked_index
    from .geometry import integrate, invert_rigid

    sweep.require_frames(2, why="sensorless reconstruction")
    truth = sweep if truth is None else truth
    first = truth.require_poses(why="--anchor first-pose")[0] if anchor == "first-pose" else np.eye(4)
    k = int(tracked_index(sweep, truth)[0]) if anchor == "first-pose" and truth is not sweep else 0
    est = estimator.predict(sweep.with_(poses=None), progress=progress)
    if sweep_angle_deg is not None:
        est = with_sweep_angle(est, sweep_angle_deg, span=angle_span, source=angle_source)
    if k == 0:
        return integrate(est.motions, anchor=first), est
    rel = integrate(est.motions)  # the first tracked frame is not frame 0: it takes its tracked pose
    return first @ invert_rigid(rel[k]) @ rel, est


def with_sweep_angle(est, angle_deg: float, *, span: tuple[int, int] | None = None, source: str = "--sweep-angle"):
    """The estimate with its tilt (``ax``) scaled so that the sweep turns by ``angle_deg`` (from frame
    ``span[0]`` to ``span[1]``; default the first to the last); the factor is in ``details["tilt_scale"]``,
    and a warning says when it is far from 1 (the estimate and the given angle disagree by more than a
    factor of 1.5: a wrong angle, or a sweep that is not a tilt). ``source`` names the angle's origin
    in errors and warnings."""
    from .errors import DC2Error, GeometryError
    from .estimators.base import motion_estimate
    from .geometry import scale_tilt_to_angle, total_angle_deg

    a, b = (0, len(est.params)) if span is None else (int(span[0]), int(span[1]))
    before = total_angle_deg(est.params[a:b])
    try:
        _, k = scale_tilt_to_angle(est.params[a:b], angle_deg)
    except GeometryError as e:
        raise DC2Error(f"{source} {angle_deg:g} deg: {e}") from None
    params = np.array(est.params, dtype=np.float64, copy=True)
    params[:, 3] *= k
    std = None if est.std is None else est.std.copy()
    if std is not None:
        std[:, 3] *= k
    warnings = list(est.warnings)
    if not 1 / 1.5 <= k <= 1.5:
        warnings.append(f"the sweep angle {angle_deg:g} deg ({source}) scales the estimated tilt by {k:.2f} (the images gave "
                        f"{before:.1f} deg): check the angle, or the sweep is not a tilt about the lateral axis")
    return motion_estimate(params, std=std, warnings=warnings,
                           details={**est.details, "tilt_scale": k, "sweep_angle_estimated_deg": before})


def _uncertainty(estimator, est, sweep, report, *, angle_given: bool = False):
    """The drift band of the estimate (report["uncertainty"]), or None without a drift model; with
    ``angle_given`` a band calibrated for a given sweep angle where the estimator has one."""
    from .uncertainty import find_drift_model, propagate

    model = find_drift_model(estimator, est, sweep.spacing, sweep_angle_given=angle_given)
    if model is None:
        report["uncertainty"] = None
        return None
    unc = propagate(est.params, model, frame_shape=sweep.shape, spacing=sweep.spacing)
    cc = report["prostate_volume_cc"]
    report["uncertainty"] = {
        "final_drift_mm_p90": unc.final_drift_mm_p90,
        "final_drift_mm_p50": unc.final_drift_mm_p50,
        "sweep_length_mm_interval": list(unc.sweep_length_mm_interval),
        # The elevational extent scales the volume: the gland's volume scales with the path length.
        "prostate_volume_cc_interval": None if cc is None else [cc * r for r in unc.length_ratio_interval],
        "final_corner_std_mm": float(unc.corner_std_mm[-1]),
        "method": "sweep-wide bias (additive + relative) + per-gap noise, Monte Carlo, split-conformal scale "
                  "(dc2core/uncertainty.py)",
        "calibrated_on": model.calibrated_on, "calibration_sweeps": model.n_sweeps,
        "geometry_note": model.geometry_warning(sweep.spacing),
    }
    return unc


def reconstruct(sweep_or_path, options: Options | None = None, *, masks="auto", out_dir=None,
                progress: Progress | None = None, **overrides) -> Reconstruction:
    """Reconstruct a sweep without its tracking: the motion is estimated from the images.

    Args:
        sweep_or_path: a :class:`Sweep` or a path :func:`dc2core.read_sweep` takes.
        options: a :class:`dc2core.options.Options` (default: the product's defaults).
        masks: per-frame prostate masks: "auto" (found beside the input), a path, a (T, H, W) array
            (with a Sweep), or None (none: the segmentation network predicts them).
        out_dir: write the outputs there (staged, renamed when complete); None = in memory only.
        progress: a :class:`Progress` (default silent).
        **overrides: any :class:`Options` field, e.g. ``model="my.safetensors"``, ``fmt="nrrd"``.

    Returns:
        :class:`Reconstruction`; with tracking in the input, ``report["metrics_vs_tracking"]``
        holds the paper's metrics (:func:`dc2core.evaluation.evaluate_sweep`).
    """
    from .estimators import load_estimator

    pre = _options(options, overrides)
    if pre.orientation_sensor is not None and pre.sweep_angle_deg is not None:
        raise DC2Error("give the sweep angle (--sweep-angle) or an orientation sensor to read it from "
                       "(--orientation-sensor), not both")
    # The tracking is never used for the estimate: a file whose tracking cannot be used is read untracked.
    # Every image is used; a frame whose tracking is invalid is left out of the metrics only.
    opts, sweep, truth, cfg, clock, progress = _start(sweep_or_path, options, overrides, masks, out_dir, progress,
                                                      tracking="optional", why="sensorless reconstruction",
                                                      all_images=True)
    _read_warnings(sweep, progress)
    angle, span, source = opts.sweep_angle_deg, None, "--sweep-angle"
    if opts.orientation_sensor is not None:
        if "orientation_sensor" not in sweep.meta:  # a Sweep given in memory, read without it
            raise DC2Error("orientation_sensor= is read from the input file (a PLUS recording); this sweep was "
                           "given in memory without its readings (read it with read_sweep(orientation_sensor=...))")
        angle, span, source = sensor_sweep_angle(sweep)
        progress.message(source)

    t0 = time.perf_counter()
    estimator = load_estimator(opts.model, device=opts.device, stride=opts.stride, batch_size=opts.batch_size)
    clock.stage("load_model", t0)
    t0 = time.perf_counter()
    poses, est = estimate_trajectory(sweep, estimator, anchor=opts.anchor, progress=progress,
                                     sweep_angle_deg=angle, truth=truth, angle_span=span,
                                     angle_source="--sweep-angle" if opts.orientation_sensor is None else
                                     "the orientation sensor's")
    clock.stage("motion", t0)
    for w in est.warnings:
        progress.message(f"warning: {w}")

    volume, seg = _volume_and_segmentation(sweep, poses, opts, cfg, clock, progress)
    writer = _start_writing(out_dir, opts, volume, seg, coverage=False)
    try:
        rec = _sensorless_report(sweep, truth, poses, est, estimator, volume, seg, cfg, opts, clock,
                                 angle=angle, angle_source=None if opts.orientation_sensor is None else source)
    except BaseException as e:
        if writer is not None:
            writer.abort(e)
        raise
    return _finish(rec, sweep, out_dir, clock, progress, writer, trajectory=True)


def _sensorless_report(sweep, truth, poses, est, estimator, volume, seg, cfg, opts: Options,
                       clock: _Clock, *, angle: float | None = None, angle_source: str | None = None) -> Reconstruction:
    """The report of a sensorless reconstruction: what estimated the motion, the drift band and,
    for a tracked input, the paper's metrics against its tracking (``truth``: the tracked frames,
    :func:`_as_sweep`; all of them, or those whose tracking is valid)."""
    from .report import base_report

    description = estimator.describe()
    report = base_report("reconstruct", sweep, poses, volume, seg, cfg,
                         list(est.warnings) + ([seg.note] if seg.note else []))
    report.update(trajectory="estimated", anchor=opts.anchor, motion_estimator=description,
                  tracking_ignored=sweep.meta.get("tracking_unusable"),
                  note="Motion estimated from the images alone (the input's tracking, if any, is used only for "
                       "the metrics)." + (" The bundled model was trained on simulated transrectal sweeps only "
                                          "(see dc2core/weights/README.md)." if description.get("bundled") else ""))
    if angle is not None:
        report["sweep_angle_given"] = {
            "deg": angle, "tilt_scale": est.details["tilt_scale"],
            "estimated_deg": est.details["sweep_angle_estimated_deg"],
            "source": angle_source or "given (--sweep-angle, or a batch manifest's sweep_angle_deg)",
            "note": "the estimated tilt (ax) scaled so that the sweep turns by the given angle; its shape along the "
                    "sweep and the other DOFs as estimated"}
    unc = _uncertainty(estimator, est, sweep, report, angle_given=angle is not None)
    if unc is not None and angle is not None:
        from .uncertainty import ANGLE_ERROR, angle_given, find_drift_model

        band = find_drift_model(estimator, est, sweep.spacing, sweep_angle_given=True)
        if angle_given(band):
            report["uncertainty"]["sweep_angle_note"] = (
                f"the band was calibrated for sweeps whose angle is given to within a Gaussian error of "
                f"{band.extra[ANGLE_ERROR]:g} deg (std): an angle further off than that drifts more")
        else:
            report["uncertainty"]["sweep_angle_note"] = (
                "the band is the estimator's without a known angle: with the tilt's total given, the scale error it "
                "allows for is gone, so it overstates the drift")
    if opts.evaluate and truth is not None and truth.n_frames < 2:
        report["warnings"].append(f"no metrics against the tracking: only {truth.n_frames} frame has valid tracking")
    elif opts.evaluate and truth is not None:
        from .evaluation import evaluate_sweep, tracked_index

        t0 = time.perf_counter()
        index = None if truth is sweep else tracked_index(sweep, truth)
        m = evaluate_sweep(truth, est.params, masks_pred=seg.per_frame, largest_component=seg.source == "predicted",
                           index=index)
        if seg.per_frame is not None and sweep.masks is not None:
            m["segmentation_reference"] = "given masks posed with the tracked trajectory"
            m["segmentation_evaluated"] = f"{seg.source} masks posed with the estimated trajectory"
        report["metrics_vs_tracking"] = m
        clock.stage("evaluate", t0)
    return Reconstruction(volume=volume, segmentation=seg.labelmap, poses=poses, motion=est.params, report=report,
                          estimate=est, uncertainty=unc)


def compound_sweep(sweep_or_path, options: Options | None = None, *, masks="auto", poses_csv=None, out_dir=None,
                   progress: Progress | None = None, **overrides) -> Reconstruction:
    """Reconstruct a tracked sweep from its own poses (what PLUS and SlicerIGT do; no network for
    the motion).

    Args as :func:`reconstruct`, plus ``poses_csv``: a per-frame frame_to_world CSV that replaces the
    file's poses. Writes volume, coverage, segmentation and report.json.

    Raises:
        SweepError: the sweep has no tracking.
    """
    from .errors import DC2Error, SweepError
    from .report import base_report

    pre = _options(options, overrides)
    if pre.sweep_angle_deg is not None or pre.orientation_sensor is not None:
        what = "sweep_angle_deg" if pre.sweep_angle_deg is not None else "orientation_sensor"
        raise DC2Error(f"{what} is for a sensorless reconstruction (dc2 reconstruct): a tracked sweep's "
                       "rotation is its tracking's")
    opts, sweep, _, cfg, clock, progress = _start(sweep_or_path, options, overrides, masks, out_dir, progress,
                                                  tracking="require", why="a sweep", poses_csv=poses_csv)
    if sweep.poses is None:
        missing = sweep.meta.get("transforms_missing")  # a Slicer sequence: what was looked for, the candidates
        raise SweepError("compound needs tracked poses, and this sweep has no tracking"
                         + (f": {missing}" if missing else "")
                         + " (use `dc2 reconstruct` for untracked sweeps, or pass --poses-csv)",
                         path=sweep.meta.get("source"))
    _read_warnings(sweep, progress)
    volume, seg = _volume_and_segmentation(sweep, sweep.poses, opts, cfg, clock, progress)
    writer = _start_writing(out_dir, opts, volume, seg, coverage=True)
    try:
        report = base_report("compound", sweep, sweep.poses, volume, seg, cfg, [seg.note] if seg.note else [])
        report.update(trajectory="tracked", pose_source=sweep.meta.get("pose_source", "the input's tracking"))
    except BaseException as e:
        if writer is not None:
            writer.abort(e)
        raise
    rec = Reconstruction(volume=volume, segmentation=seg.labelmap, poses=sweep.poses, motion=None, report=report)
    return _finish(rec, sweep, out_dir, clock, progress, writer, trajectory=False)
