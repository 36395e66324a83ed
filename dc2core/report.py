"""What a reconstruction writes: one report schema and one writer for every command.

``dc2 reconstruct`` (sensorless), ``dc2 compound`` (tracked), ``dc2 batch`` and the Slicer module
all write an output folder through :func:`write_outputs`, staged and renamed into place when
complete (:class:`dc2core.io.outputs.OutputDir`). ``report.json`` holds (docs/file-formats.md):

- ``command``, ``input``, ``input_format``, ``frames``, ``frame_shape``, ``pixel_spacing_mm``,
  ``pixel_spacing_source``, ``source_dicom`` (a DICOM input's scanner and UIDs), ``calibration``
  (the Image->Probe calibration used and how far it is from rigid, or null);
- ``volume``: grid ``size``, ``spacing_mm``, ``origin_mm``, ``direction`` (LPS), ``hit_fraction``;
- ``compounding``: the :class:`~dc2core.compounding.CompoundConfig` used;
- ``segmentation`` (``source``, ``prostate_volume_cc``) or null, and ``prostate_volume_cc``;
- ``sweep_length_mm``: path length of the frame centre along the trajectory used;
- ``sweep_angle_deg``: the rotation between the first and the last frame along it (for a sweep
  that tilts about one axis, how far it tilted in all: the number a sensorless estimate gets most
  wrong, docs/results.md "Where the drift comes from");
- ``trajectory``: ``"estimated"`` (with ``motion_estimator``: what estimated it) or ``"tracked"``;
- ``warnings``, ``timings_s`` (read, load_model, motion, compound, segmentation, evaluate, write,
  total; ``segmentation`` is the wall time the segmentation adds to the volume's; where its
  network ran beside the compounding, ``segmentation_network_during_compound`` is its own time), ``files``;
- ``metrics_vs_tracking`` for a sensorless run of a tracked input (:mod:`dc2core.evaluation`);
- ``uncertainty`` (sensorless: the calibrated drift band, :mod:`dc2core.uncertainty`, or null),
  ``segmentation.confidence`` (predicted masks: :mod:`dc2core.segmentation.confidence`) and
  ``trust`` (``verdict`` ok / doubtful and its ``reasons``: :mod:`dc2core.trust`).
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

__all__ = ["base_report", "sweep_length_mm", "sweep_angle_deg", "frame_centre_mm", "write_trajectory_csv",
           "write_outputs", "OutputWriter"]


def frame_centre_mm(sweep) -> np.ndarray:
    """(3,) image-frame position (mm) of the centre of the frame."""
    h, w = sweep.shape
    sx, sy = sweep.spacing
    return np.array([(w - 1) / 2 * sx, (h - 1) / 2 * sy, 0.0])


def sweep_length_mm(poses: np.ndarray, point_image_mm: np.ndarray) -> float:
    """Path length (mm) of one image point (x, y, 0) carried by (T, 4, 4) poses."""
    p = poses[:, :3, :3] @ np.asarray(point_image_mm, float) + poses[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def sweep_angle_deg(poses: np.ndarray) -> float:
    """Rotation angle (deg) from the first to the last of (T, 4, 4) poses' orientations."""
    from .geometry import rotation_angle_deg

    return rotation_angle_deg(poses[0, :3, :3].T @ poses[-1, :3, :3])


def base_report(command: str, sweep, poses, volume, seg, compound_config, warnings) -> dict:
    """The part of ``report.json`` every command shares (see the module docstring)."""
    voxel_cc = float(volume.grid.voxel_volume_mm3) / 1000.0
    cc = None if seg.labelmap is None else float(seg.labelmap.sum() * voxel_cc)
    seg_info = None if seg.labelmap is None else {"source": seg.source, "prostate_volume_cc": cc}
    if seg_info is not None and getattr(seg, "model", None) is not None:
        seg_info["model"] = seg.model
    if seg_info is not None and seg.source == "predicted":
        from .segmentation.confidence import segmentation_confidence

        # at the network's resolution (FrameProbabilities.small): the margins are the network's own
        seg_info["confidence"] = segmentation_confidence(seg.per_frame.small)
    if seg_info is not None and seg.per_frame is not None:
        from .segmentation.confidence import coverage, imaging_field

        # whether the sweep imaged the whole gland, from the masks that were posed (the network's
        # p >= 0.5 at its resolution, or the given outlines) and the compounder's imaging field
        masks = seg.per_frame.small >= 0.5 if seg.source == "predicted" else seg.per_frame
        field = getattr(volume, "field", None)  # the compounder's, already found
        field = imaging_field(sweep) if field is None else field
        seg_info["coverage"] = coverage(masks, field=field, largest=seg.source == "predicted")
    return {
        "command": command,
        "input": str(sweep.meta.get("source", sweep.name)),
        # which reader read it (plus-metafile, slicer-scene, dicom, ...; docs/file-formats.md), and where
        # its pixel size came from (ElementSpacing, calibration, ultrasound region, spacing=, ...)
        "input_format": sweep.meta.get("format"),
        "frames": sweep.n_frames,
        "frame_shape": list(sweep.shape),
        "pixel_spacing_mm": list(sweep.spacing),
        "pixel_spacing_source": sweep.meta.get("spacing_source"),
        # a DICOM input's scanner and UIDs (study, series, instance: to find the patient's MRI by), or null
        "source_dicom": sweep.meta.get("dicom"),
        "sweep_length_mm": sweep_length_mm(poses, frame_centre_mm(sweep)),
        "sweep_angle_deg": sweep_angle_deg(poses),
        "volume": {
            "size": [int(s) for s in volume.grid.size],
            "spacing_mm": [float(s) for s in volume.grid.spacing],
            "origin_mm": [float(s) for s in volume.grid.origin],
            "direction": np.asarray(volume.grid.direction).round(9).tolist(),
            "hit_fraction": float(volume.hit_fraction),
        },
        "compounding": asdict(compound_config),
        "segmentation": seg_info,
        "prostate_volume_cc": cc,
        # How far the calibration is from rigid (the motion network works in its rigid image frame).
        "calibration": sweep.meta.get("calibration"),
        # the frames' values mapped onto 0..255 (16-bit, float: dc2core.io.read.to_bmode_scale), or null
        "intensity": sweep.meta.get("intensity"),
        "warnings": list(warnings) + list(sweep.meta.get("read_warnings", []))
        + list(sweep.meta.get("plus_settings_notes", []))
        + ([sweep.meta["intensity"]["note"]] if sweep.meta.get("intensity") else []),
    }


def write_trajectory_csv(poses: np.ndarray, path: Path, uncertainty=None) -> None:
    """One row per frame: index, the 16 numbers of frame_to_world row by row (mm), and with an
    ``uncertainty`` (:class:`~dc2core.uncertainty.TrajectoryUncertainty`) two more columns,
    ``centre_std_mm`` and ``corner_std_mm``: the frame's position spread (readers of the first 17
    columns are unaffected)."""
    header = "frame," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4))
    cols = [np.arange(len(poses)), poses.reshape(len(poses), 16)]
    if uncertainty is not None:
        header += ",centre_std_mm,corner_std_mm"
        cols += [uncertainty.centre_std_mm, uncertainty.corner_std_mm]
    rows = np.column_stack(cols)
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt=["%d"] + ["%.9g"] * (rows.shape[1] - 1))


#: The segmentation's closed surface (VTK polydata, world mm, LPS), written beside it when it is not empty.
SURFACE_FILE = "prostate_surface.vtk"


def _write_surface(segmentation, grid, path) -> dict:
    from .surface import segmentation_surface, surface_summary, write_surface

    poly = segmentation_surface(segmentation, grid)
    if poly is None:
        return None
    write_surface(poly, path)
    return surface_summary(poly)


class OutputWriter:
    """:func:`write_outputs` in two halves, so that the images are written (compressed, outside the
    GIL, two at a time) while the rest of the report is computed: :meth:`images` as soon as the
    volume and segmentation exist, :meth:`finish` once the report is complete (trajectory files,
    then ``report.json``, then the staging folder renamed into place). :meth:`abort` (or any
    error in :meth:`finish`) removes the staging folder: no half-written output appears."""

    def __init__(self, out_dir, *, fmt: str = "nii.gz", overwrite: bool = False):
        from .io.outputs import OutputDir

        self.fmt = fmt
        self._dir = OutputDir(out_dir, overwrite=overwrite)
        self.stage = self._dir.__enter__()
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dc2-write")
        self._jobs = []  # (role, file name, future)
        self._open = True

    @classmethod
    def start(cls, out_dir, volume, segmentation=None, *, fmt: str = "nii.gz", overwrite: bool = False,
              coverage: bool = False) -> "OutputWriter":
        """A writer with :meth:`images` under way (the staging folder removed if that fails)."""
        writer = cls(out_dir, fmt=fmt, overwrite=overwrite)
        try:
            writer.images(volume, segmentation, coverage=coverage)
        except BaseException as e:
            writer.abort(e)
            raise
        return writer

    def _submit(self, role: str, name: str, write) -> None:
        self._jobs.append((role, name, self._pool.submit(write, self.stage / name)))

    def images(self, volume, segmentation=None, *, coverage: bool = False) -> None:
        """Start writing ``volume`` (a :class:`~dc2core.compounding.Volume`; its coverage too when
        ``coverage``) and the ``segmentation`` labelmap on its grid (None: none)."""
        from .io.itk import slicer_segmentation_fields, write_image

        grid, fmt = volume.grid, self.fmt
        self._submit("volume", f"volume.{fmt}", lambda p: write_image(volume.image, grid, p))
        if coverage:
            self._submit("coverage", f"coverage.{fmt}", lambda p: write_image(volume.coverage, grid, p))
        if segmentation is not None:
            # as NRRD with the header fields that make 3D Slicer load it as a segmentation ("prostate")
            self._submit("segmentation", f"segmentation.{fmt}",
                         lambda p: write_image(np.asarray(segmentation, dtype=np.uint8), grid, p,
                                               nrrd_fields=slicer_segmentation_fields(segmentation)
                                               if fmt == "nrrd" else None))
            if np.any(segmentation):  # its closed surface, for surface-based fusion (dc2core/surface.py)
                self._submit("surface", SURFACE_FILE, lambda p: _write_surface(segmentation, grid, p))

    def finish(self, rec, sweep, *, trajectory: bool = True) -> dict:
        """Write the trajectory files (``trajectory=True``), wait for every file, then ``report.json``
        (with ``files`` and ``timings_s["write"]``: the time spent here) and move the folder into place."""
        from .io import write_plus_metafile

        t0 = time.perf_counter()
        try:
            if trajectory:
                self._submit("trajectory_csv", "trajectory.csv",
                             lambda p: write_trajectory_csv(rec.poses, p, rec.uncertainty))
                self._submit("trajectory_metafile", "trajectory.igs.mha",
                             lambda p: write_plus_metafile(sweep.with_(poses=rec.poses, masks=None), p))
            skipped = set()
            for role, _, f in self._jobs:
                done = f.result()  # re-raises a writer's error: the staging folder is then removed
                if role == "surface":  # None: a speck too small to have one (nothing written)
                    if done is None:
                        skipped.add(role)
                    else:
                        rec.report["surface"] = done
            files = {role: name for role, name, _ in self._jobs if role not in skipped}
            rec.report["files"] = files
            timings = rec.report.setdefault("timings_s", {})
            timings["write"] = time.perf_counter() - t0  # what the writes added once the report was complete
            timings["total"] = timings.get("total", 0.0) + timings["write"]
            (self.stage / "report.json").write_text(json.dumps(rec.report, indent=2, default=float) + "\n")
        except BaseException as e:
            self.abort(e)
            raise
        self._pool.shutdown(wait=True)
        self._open = False
        self._dir.__exit__(None, None, None)
        return files

    def abort(self, exc: BaseException | None = None) -> None:
        """Stop: wait for the writes under way, remove the staging folder."""
        if not self._open:
            return
        self._open = False
        self._pool.shutdown(wait=True, cancel_futures=True)
        err = exc if exc is not None else RuntimeError("aborted")
        self._dir.__exit__(type(err), err, None)


def write_outputs(rec, sweep, out_dir, *, fmt: str = "nii.gz", overwrite: bool = False,
                  coverage: bool = False, trajectory: bool = True) -> dict:
    """Write a :class:`~dc2core.pipeline.Reconstruction` into ``out_dir`` atomically (an
    :class:`OutputWriter` in one go).

    Files: ``volume.<fmt>``, ``segmentation.<fmt>`` (when there is one) and its surface
    ``prostate_surface.vtk`` (when it is not empty; ``report["surface"]`` summarises it), ``coverage.<fmt>``
    (``coverage=True``), ``trajectory.csv`` and ``trajectory.igs.mha`` (``trajectory=True``), and
    ``report.json`` last. The files are written two at a time (their compression runs outside
    the GIL). Returns {role: file name}, also put in ``rec.report["files"]``.
    """
    writer = OutputWriter.start(out_dir, rec.volume, rec.segmentation, fmt=fmt, overwrite=overwrite, coverage=coverage)
    return writer.finish(rec, sweep, trajectory=trajectory)
