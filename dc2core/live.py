"""Live sensorless reconstruction from an OpenIGTLink stream (``dc2 live``, docs/live.md).

``dc2 live`` connects as a client to an OpenIGTLink server (PLUS Server, or 3D Slicer's
OpenIGTLinkIF in server mode), and answers every IMAGE message of the image device with one
TRANSFORM message on the transform device: that frame's pose, estimated causally from the frames
received so far. When the stream stops it reconstructs the received sweep offline with
:func:`dc2core.pipeline.reconstruct` (the same outputs as ``dc2 reconstruct``).

Convention (every matrix 4x4, mm; ``a_to_b`` maps frame a to frame b)
--------------------------------------------------------------------
- OpenIGTLink matrices are RAS. An IMAGE message carries ``A_t = ijk_to_ras`` (pixel scale and
  orientation included); its pixel (row i, col j) is ``ijk = (j, i, 0)`` and Slicer shows it at
  ``A_t @ (j, i, 0, 1)``. The coordinate-system field of the IMAGE header is not used: Slicer's
  image converter (OpenIGTLinkIO) reads the matrix as RAS whatever the field says, and so does
  dc2 (pyigtl marks its images "lps" by default, with the matrix unchanged).
- ``placement_t`` (image frame -> RAS, rigid) is ``A_t`` without its scale: columns ``u``, ``v``
  (the unit column and row directions), ``u x v`` and the origin ``A_t[:, 3]``; the spacing
  ``(sx, sy)`` is the norms of ``A_t``'s first two columns, unless ``--calibration`` or
  ``--pixel-spacing`` gives it (:mod:`dc2core.live_input`: then ``pixel_fix``, below, rescales the
  image to it, and carries a non-rigid calibration's residual). The image frame is DC2's: pixel
  (i, j) at ``(j sx, i sy, 0)`` (docs/conventions.md).
- ``F_t`` (image frame t -> image frame 0) is the causal trajectory: ``F_0 = I``,
  ``F_t = F_(t-1) @ M_(t-1)`` with ``M_(t-1)`` the estimated motion of gap t-1.
- World: frame 0 stays where its IMAGE placed it. Frame t's pixel is meant at RAS
  ``placement_0 @ F_t @ pixel_fix @ diag(mx, my, 1, 1) @ (j, i, 0, 1)`` (``mx, my``: the IMAGE
  matrix's spacing; without a calibration or --pixel-spacing ``pixel_fix = I`` and that is
  ``placement_0 @ F_t @ (j sx, i sy, 0, 1)``). The TRANSFORM sent for frame t is therefore
  ``T_t = placement_0 @ F_t @ pixel_fix @ inv(placement_t)`` (``T_0 = I`` when ``pixel_fix = I``):
  set as the *parent transform of the image node* in Slicer, it moves the displayed pixel
  ``A_t @ ijk`` to ``T_t @ A_t @ ijk``, which is that point.
- Files (ITK, LPS physical mm): ``trajectory_live.csv`` holds ``LPS_TO_RAS @ placement_0 @ F_t``
  (``LPS_TO_RAS = diag(-1, -1, 1, 1)``, its own inverse), so a pixel's RAS point is
  ``LPS_TO_RAS @ trajectory_live[t] @ image_affine @ (j sx, i sy, 0, 1)`` (``image_affine``: a
  non-rigid calibration's residual, else I); the offline outputs are anchored at the
  same first pose, so the volume overlays the live slices in Slicer.

Causal estimate, O(1) per frame: a network of N frames sees the window of the last N frames; each
frame is preprocessed once (crop and resize with the geometry fitted on the first full window)
into a ring buffer, and each new frame costs one forward pass of one window and one matrix
product. Gap t-1 is covered, causally, by one window only (the newest, frames t-N+1..t): its mean
motion (paper eq. 1) is the estimate of gap t-1. The later windows that also cover that gap, and
their SE(3) average, are what the offline pass uses. The first estimate needs N frames: frames
1..N-2 are sent at frame 0's pose, and frame N-1 at ``F_0 @ W^(N-1)`` (W: the first window's mean
motion), so the chain is back on track from there. A classical estimator (``.json``) works on the
last 2 frames; a blend (``dc2core/weights/dc2net_speckle_blend.json``) runs its first member live and the
whole blend in the offline re-estimate. A gap the estimator cannot estimate (blank frames: no fan yet) keeps the last pose.

Intensities: 8-bit frames are used as they arrive. Any other scalar type is brought to the 0..255
B-mode scale for the live estimate by one map fixed at the first non-uniform IMAGE
(:class:`dc2core.live_input.StreamScale`, said once on stderr and in ``report.json`` ``warnings``),
and the offline pass applies :func:`dc2core.io.read.to_bmode_scale` to the whole received sweep, as
``dc2 reconstruct`` does to a file. Colour frames become grey by BT.601 luma, as in the file readers.
"""
from __future__ import annotations

import contextlib
import json
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DC2Error, StreamError, SweepError
from .io.igtl import IGTLConnection, image_geometry
from .io.plus import nearest_rotation, sensor_key
from .live_input import LiveInput, StreamScale
from .live_tracker import CausalReadings, CausalTiltScale, CausalTracker

__all__ = ["CausalTracker", "LiveResult", "run_live", "LPS_TO_RAS", "DEFAULT_PORT", "IMAGE_DEVICE",
           "TRANSFORM_DEVICE"]

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
DEFAULT_PORT = 18944
IMAGE_DEVICE = "Image_Reference"
TRANSFORM_DEVICE = "DC2ImageToReference"
MAX_BATCH = 8  # queued IMAGEs answered in one forward pass
IGTL_NAME_BYTES = 20  # an OpenIGTLink header's device name (IGTL_HEADER_NAME_SIZE): longer names are cut
IGTL_DEVICE_NAME_KEY = "IGTL_DEVICE_NAME"  # OpenIGTLink 3 metadata: the whole name
#: The progress stage dc2 live starts once SIGINT / SIGTERM stop the stream instead of killing it
#: (a caller that sent a stop before may have had it ignored: SlicerDC2Lib.live sends it again).
STOP_READY_STAGE = "connect"


# -- the session ----------------------------------------------------------------------------------

@dataclass
class LiveResult:
    """What :func:`run_live` did.

    Attributes:
        frames: IMAGE messages used (each answered by a TRANSFORM unless the connection broke).
        transforms_sent: TRANSFORM messages written.
        stopped: "frames", "closed", "signal", "idle" or "error".
        message: one line saying why it stopped.
        error: True when it stopped on a stream error or the offline pass failed (exit 2).
        out_dir: the written folder; report: its report.json.
    """

    frames: int
    transforms_sent: int
    stopped: str
    message: str
    error: bool
    out_dir: Path | None = None
    report: dict = field(default_factory=dict)


@contextlib.contextmanager
def _stop_on_signals(event: threading.Event):
    """SIGINT / SIGTERM set ``event`` (and ``event.signum``) instead of killing the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in sigs}

    def handler(signum, frame):  # noqa: ARG001 - signal's signature
        event.signum = signum
        event.set()

    for s in sigs:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


class _Stream:
    """The receive -> estimate -> answer loop over one connection."""

    def __init__(self, conn, tracker, inp: LiveInput, *, image_device, transform_device, progress, max_frames,
                 timeout, sensor: str | None = None):
        self.conn, self.tracker, self.input, self.progress = conn, tracker, inp, progress
        self.image_device, self.transform_device = image_device, transform_device
        self.max_frames, self.timeout = max_frames, timeout
        self.where = f"{conn.host}:{conn.port}"
        self.source = f"openigtlink://{self.where}/{image_device}"
        self.frames, self.timestamps, self.poses, self.arrivals = [], [], [], []
        self.latency_ms, self.compute_ms, self.batch_sizes = [], [], []
        self.shape = self.matrix_spacing = self.placement0 = self.geometry = None
        self.ignored: dict[tuple[str, str], int] = {}
        self.scale = StreamScale(image_device)  # the frames as the live estimate sees them (0..255)
        self.coordinate_field = None
        self.sent = 0
        self.send_error = None
        # an orientation sensor's TRANSFORM messages (--orientation-sensor): (header timestamp, arrival, 4x4)
        self.sensor = None if sensor is None else sensor_key(sensor)
        self.sensor_readings: list[tuple[float, float, np.ndarray]] = []
        # the causal poses sent turn as the sensor has so far (CausalTiltScale), from its valid readings
        self.tilt = None if sensor is None else CausalTiltScale()
        self._readings = CausalReadings()  # the valid ones, for the live poses

    def _ignore(self, item) -> None:
        key = (item.type_name, item.device)
        if key not in self.ignored:
            why = f" (undecodable: {item.text})" if item.kind == "bad" else ""
            self.progress.message(f"ignoring {item.type_name} messages of device '{item.device}'{why}: dc2 live "
                                  f"reads the IMAGE messages of '{self.image_device}'")
        self.ignored[key] = self.ignored.get(key, 0) + 1

    def _seen(self) -> str:
        return "; it received only " + ", ".join(f"{n} {t} of '{d}'" for (t, d), n in self.ignored.items()) \
            if self.ignored else ""

    def run(self, stop: threading.Event) -> tuple[str, str, bool]:
        """Stream until a stop; returns (reason, one-line message, is_error)."""
        deadline = time.monotonic() + self.timeout
        last_report = 0.0
        while True:
            n = len(self.frames)
            if self.max_frames and n >= self.max_frames:
                return "frames", f"received the {n} frames asked for (--frames)", False
            if stop.is_set():
                item = self.conn.get(0)  # finish what already arrived, then stop
                if item is None or item.kind != "message":
                    name = signal.Signals(getattr(stop, "signum", signal.SIGINT)).name
                    return "signal", f"stopped by {name} after {n} frames", False
            else:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    if n == 0:
                        raise StreamError(f"connected to {self.where}, but no IMAGE message of device "
                                        f"'{self.image_device}' arrived within {self.timeout:g} s (--timeout)"
                                        f"{self._seen()}")
                    return "idle", f"no IMAGE for {self.timeout:g} s (--timeout): stopped after {n} frames", False
                item = self.conn.get(min(0.05, remaining))
                if item is None:
                    continue
            batch, end = [], None  # the IMAGEs queued up behind this one are answered together
            while item is not None:
                end = self._take(item, batch, n)
                full = len(batch) >= MAX_BATCH or (self.max_frames and n + len(batch) >= self.max_frames)
                if end is not None or full:
                    break
                item = self.conn.get(0)
            if batch:
                self._answer(batch)
                deadline = time.monotonic() + self.timeout
            if end is not None:
                return end
            if batch and time.monotonic() - last_report > 0.25:
                last_report = time.monotonic()
                self.progress.update(len(self.frames), self.max_frames or len(self.frames),
                                     latency_ms=round(self.latency_ms[-1], 1) if self.latency_ms else None)

    def _take(self, item, batch: list, n0: int):
        """Add an IMAGE of the device to ``batch``; ignore other messages; a stop: (reason, message, error)."""
        n = n0 + len(batch)
        if item.kind in ("closed", "error"):
            if n == 0:
                raise StreamError(f"the server at {self.where} closed the connection ({item.text}) before any IMAGE "
                                f"of device '{self.image_device}'{self._seen()}")
            what = "closed the connection" if item.kind == "closed" else f"connection failed ({item.text})"
            return "closed", f"the server {what} after {n} frames", item.kind == "error"
        if self._sensor_reading(item):
            return None
        if item.type_name != "IMAGE" or item.device != self.image_device:
            self._ignore(item)
            return None
        try:
            if item.kind != "message":
                raise StreamError(f"IMAGE {n} of device '{self.image_device}' cannot be decoded ({item.text})")
            frame, spacing, placement = image_geometry(item.message, device=self.image_device)
            if n == 0:  # a placeholder spacing without --calibration is refused here (SweepError)
                self.geometry = self.input.first_frame(frame, spacing, source=self.source,
                                                       image_device=self.image_device)
                for w in self.geometry.warnings:
                    self.progress.message(f"warning: {w}")
                self.tracker.field = self.geometry.field
                self.shape, self.matrix_spacing, self.placement0 = frame.shape, spacing, placement
                self.coordinate_field = getattr(item.message, "world_coordinate_system", None)
            elif frame.shape != self.shape or not np.allclose(spacing, self.matrix_spacing, rtol=1e-4, atol=0):
                first = self.matrix_spacing
                raise StreamError(f"IMAGE {n} of device '{self.image_device}' is {frame.shape[0]} x {frame.shape[1]} "
                                f"pixels of {spacing[0]:.4g} x {spacing[1]:.4g} mm, the stream started with "
                                f"{self.shape[0]} x {self.shape[1]} of {first[0]:.4g} x {first[1]:.4g} mm "
                                "(a new depth or probe setting starts a new sweep)")
        except StreamError as e:
            if n == 0:
                raise
            return "error", f"{e}: stopped after {n} frames", True
        seen = self.scale.map(frame, n, item.message.image.dtype,  # what the live estimate sees (0..255)
                              say=lambda w: self.progress.message(f"warning: {w}"))
        batch.append((item, frame, seen, placement))
        return None

    def _sensor_reading(self, item) -> bool:
        """Keep a TRANSFORM of the orientation sensor's device: ``NAME`` or ``NAMETransform``, cut to the
        20 bytes of an OpenIGTLink device name (PLUS Server's ``OrientationSensorToTracker`` arrives as
        ``OrientationSensorToT``), or whole in OpenIGTLink 3's ``IGTL_DEVICE_NAME`` metadata."""
        if self.sensor is None or item.kind != "message" or item.type_name != "TRANSFORM":
            return False
        names = {self.sensor, self.sensor + "Transform"}
        long_name = (getattr(item.message, "metadata", None) or {}).get(IGTL_DEVICE_NAME_KEY)
        if long_name is not None:  # OpenIGTLink 3 names the device whole: that decides
            if str(long_name).strip() not in names:
                return False
        elif item.device not in names | {n.encode("utf-8")[:IGTL_NAME_BYTES].decode("utf-8", "ignore") for n in names}:
            return False
        m = np.asarray(item.message.matrix, dtype=np.float64).reshape(4, 4)
        self.sensor_readings.append((float(item.message.timestamp), float(item.arrival), m))
        rot, _ = nearest_rotation(m)  # (non-finite, singular, mirrored: left out, as offline)
        if rot is not None:
            self._readings.add(float(item.message.timestamp), float(item.arrival), rot)
        return True

    def drain_sensor(self, wait: float = 0.1) -> None:
        """After the last IMAGE used: the sensor readings still on their way (a server may send a frame's
        TRANSFORMs after its IMAGE), for at most ``wait`` s; anything else is dropped."""
        end = time.monotonic() + wait
        while self.sensor is not None and (left := end - time.monotonic()) > 0:
            item = self.conn.get(min(0.02, left))
            if item is not None and item.kind in ("closed", "error"):
                return
            if item is not None:
                self._sensor_reading(item)

    def _answer(self, batch: list) -> None:
        """Estimate the poses of the batch's frames and send their TRANSFORMs, in order."""
        from pyigtl import TransformMessage

        from .geometry import invert_rigid

        started = time.perf_counter()
        self.batch_sizes.append(len(batch))
        poses = self.tracker.add([seen for _, _, seen, _ in batch], self.geometry.spacing)
        for (item, frame, _, placement), pose in zip(batch, poses):
            if self.tilt is not None:  # turned as far as the orientation sensor has so far
                pose = self.tilt.add(pose, self._readings.for_frame(float(item.message.timestamp), float(item.arrival)))
            self.frames.append(frame)  # as received: the offline pass rescales the whole sweep
            self.timestamps.append(float(item.message.timestamp))
            self.arrivals.append(item.arrival)
            self.poses.append(pose)
            if self.send_error is not None:
                continue
            matrix = self.placement0 @ pose @ self.geometry.pixel_fix @ invert_rigid(placement)
            try:
                self.conn.send(TransformMessage(matrix, timestamp=item.message.timestamp,
                                                device_name=self.transform_device))
            except OSError as e:  # keep the frame; the loop sees the closed connection next
                self.send_error = str(e)
                continue
            self.sent += 1
            done = time.perf_counter()
            self.latency_ms.append((done - item.arrival) * 1e3)
            self.compute_ms.append((done - started) * 1e3)


def run_live(options=None, *, out_dir, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
             image_device: str = IMAGE_DEVICE, transform_device: str = TRANSFORM_DEVICE,
             max_frames: int | None = None, timeout: float = 10.0, progress=None) -> LiveResult:
    """Stream, answer every IMAGE with its causal pose, then reconstruct what arrived into ``out_dir``.

    Args:
        options: a :class:`dc2core.options.Options` (model, device, volume, segmentation, format,
            overwrite; calibration, pixel_spacing, plus_settings: :mod:`dc2core.live_input`); the
            trajectory's anchor is the first IMAGE's placement (module docstring).
            ``sweep_angle_deg``, or ``orientation_sensor`` (the device name of an IMU's TRANSFORM
            messages, e.g. PLUS Server's ``OrientationSensorToTracker``: the angle it turned from the
            first to the last frame), scales the offline trajectory's tilt as ``dc2 reconstruct``
            does; the live poses are the images' alone.
        out_dir: output folder (refused before connecting if it exists, unless ``overwrite``).
        host, port: the OpenIGTLink server.
        image_device, transform_device: device names of the IMAGE read and the TRANSFORM sent.
        max_frames: stop after this many frames (None: until the server closes, a signal, or
            ``timeout`` s without an IMAGE).
        timeout: s to wait for the server, for the first IMAGE, and between IMAGEs.
        progress: a :class:`dc2core.progress.Progress`.

    Raises:
        StreamError: no server, or no usable IMAGE arrived (then nothing is written).
        FileFormatError, SweepError: a bad calibration or PLUS settings file (before connecting), a
            placeholder IMAGE spacing without a calibration (at the first IMAGE); nothing written.
    """
    from .estimators import load_estimator
    from .io.outputs import check_output_dir
    from .options import Options
    from .progress import Progress

    opts = options if options is not None else Options()
    progress = progress or Progress("none")
    check_output_dir(out_dir, overwrite=opts.overwrite)
    if opts.orientation_sensor is not None and opts.sweep_angle_deg is not None:
        raise DC2Error("give the sweep angle (--sweep-angle) or an orientation sensor to read it from "
                       "(--orientation-sensor), not both")
    inp = LiveInput.read(opts)
    estimator = load_estimator(opts.model, device=opts.device, batch_size=opts.batch_size)
    tracker = CausalTracker(estimator)
    stop = threading.Event()
    with _stop_on_signals(stop):
        progress.stage(STOP_READY_STAGE)  # from here a SIGINT stops the stream (the Slicer module waits for it)
        conn = IGTLConnection(host, port, timeout=timeout, cancel=stop)
        progress.message(f"connected to {host}:{port}; answering IMAGE '{image_device}' with TRANSFORM "
                         f"'{transform_device}'")
        stream = _Stream(conn, tracker, inp, image_device=image_device, transform_device=transform_device,
                         progress=progress, max_frames=max_frames, timeout=timeout, sensor=opts.orientation_sensor)
        progress.stage("live", total=max_frames)
        try:
            reason, message, error = stream.run(stop)
            if reason == "frames":
                stream.drain_sensor()
        finally:
            conn.close()
    if not stream.frames:  # stopped by a signal before the first IMAGE
        raise StreamError(f"{message}: no IMAGE of device '{image_device}' arrived, nothing written")
    if not error:
        progress.message(message)  # an error is printed once, by the caller (see LiveResult)
    return _write(stream, tracker, opts, out_dir=Path(out_dir), where=f"{host}:{port}", reason=reason,
                  message=message, error=error, progress=progress)


def _sensor_readings(stream: _Stream) -> tuple[dict, dict, list[str]]:
    """The orientation sensor's readings paired with the received frames: (``meta["orientation_sensor"]``
    as the file readers give it, ``report["live"]["orientation_sensor"]``, warnings).

    A reading that is not a rotation (non-finite, singular, mirrored) is left out, with a warning,
    before anything is paired. A frame takes the reading whose timestamp is its IMAGE's (PLUS Server
    stamps a tracked frame's IMAGE and TRANSFORMs with one time), or the SLERP between the two around
    it (:func:`dc2core.io.timing.pair_by_time`); of readings that repeat a timestamp the first is
    kept. Readings whose timestamps lie mostly outside the images' time span (another clock), or are
    mostly the same (a sender that stamps nothing), are paired by arrival instead, with a warning.

    Raises:
        SweepError: no reading of the device arrived, or none of them is a rotation.
    """
    from .io.plus import nearest_rotation
    from .io.timing import TOLERANCE_S, pair_by_time

    name, raw = stream.sensor, stream.sensor_readings
    section = {"device": name, "readings": len(raw), "paired_by": None, "frames_with_reading": 0}
    if not raw:
        seen = sorted({d for (typ, d) in stream.ignored if typ == "TRANSFORM"})
        raise SweepError(f"orientation sensor {name!r}: no TRANSFORM message of device '{name}' arrived (TRANSFORM "
                         f"devices received: {', '.join(seen) or 'none'}); the frames are kept: reconstruct them with "
                         "--sweep-angle DEG if the angle is known", path=stream.source)
    warnings, keep, why = [], [], {}
    for ts, arr, m in raw:
        r, bad = nearest_rotation(m)
        if r is None:
            why[bad] = why.get(bad, 0) + 1
            continue
        m4 = np.eye(4)
        m4[:3, :3] = r
        keep.append((ts, arr, m4))
    if why:
        left = ", ".join(f"{n} {w}" for w, n in why.items())
        warnings.append(f"orientation sensor '{name}': {sum(why.values())} of its {len(raw)} readings are not "
                        f"rotations ({left}): left out")
    if not keep:
        raise SweepError(f"orientation sensor {name!r}: none of its {len(raw)} readings is a rotation ({left}); the "
                         "frames are kept: reconstruct them with --sweep-angle DEG if the angle is known",
                         path=stream.source)
    ts, arr, mats = (np.asarray(x) for x in zip(*keep))
    _, first = np.unique(ts, return_index=True)
    it = np.asarray(stream.timestamps, dtype=np.float64)
    pad = max(TOLERANCE_S, float(np.median(np.diff(np.sort(it)))) if it.size > 1 else 0.0)
    inside = (ts[first] >= it.min() - pad) & (ts[first] <= it.max() + pad)  # on the images' clock
    by_time = first.size >= 0.5 * ts.size and inside.mean() >= 0.5
    if by_time:
        if first.size < ts.size:
            warnings.append(f"orientation sensor '{name}': {ts.size - first.size} of its readings repeat another's "
                            "timestamp: the first of each kept")
        first = np.sort(first)
        keys, mats = (np.asarray(stream.timestamps), ts[first]), mats[first]
    else:
        keys = (np.asarray(stream.arrivals), arr)
        warnings.append(f"orientation sensor '{name}': its readings' timestamps are not on the images' clock (they "
                        "repeat, or lie mostly outside the images' time span): paired by arrival instead, which can "
                        "put a reading a frame late")
    pairing = pair_by_time(*keys, mats, np.ones(len(mats), bool))
    rotations = np.where(pairing.ok[:, None, None], pairing.matrices[:, :3, :3], np.nan)
    section.update(paired_by="timestamp" if by_time else "arrival", frames_with_reading=int(pairing.ok.sum()))
    return {"name": name + "Transform", "rotations": rotations, "ok": pairing.ok}, section, warnings


def _live_section(stream: _Stream, tracker: CausalTracker, where: str, reason: str, message: str) -> dict:
    lat = np.asarray(stream.latency_ms)
    arr = np.asarray(stream.arrivals)
    geom = stream.geometry
    return {
        "server": where, "image_device": stream.image_device, "transform_device": stream.transform_device,
        "frames_received": len(stream.frames), "transforms_sent": stream.sent, "stopped": reason,
        "stop_message": message,
        "latency_ms": None if lat.size == 0 else {
            "median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)), "max": float(lat.max()),
            "compute_median": float(np.median(stream.compute_ms)), "largest_batch": max(stream.batch_sizes),
            "measured": "from an IMAGE's last byte read off the socket to its TRANSFORM written to it; compute: "
                        "from taking the IMAGE off the queue to writing its TRANSFORM"},
        "arrival_rate_hz": float((arr.size - 1) / (arr[-1] - arr[0])) if arr.size > 1 and arr[-1] > arr[0] else None,
        "causal_estimator": {"kind": (tracker.estimator.describe() or {}).get("kind"), "window_frames": tracker.window,
                             "inplane": tracker.inplane,
                             "first_estimated_frame": tracker.first_estimate,
                             "gaps_without_estimate": tracker.gaps_without_estimate},
        "image_coordinate_field": stream.coordinate_field,
        "pixel_spacing_source": geom.source, "image_matrix_spacing_mm": list(geom.matrix_spacing),
        "pixel_fix": geom.pixel_fix.tolist(),
        "intensity": stream.scale.info,
        "ignored_messages": [{"type": t, "device": d, "count": c} for (t, d), c in stream.ignored.items()],
        "world": "LPS physical mm; frame 0 where its IMAGE matrix placed it (RAS converted to LPS). TRANSFORM t = "
                 "LPS_TO_RAS @ trajectory_live[t] @ pixel_fix @ inv(placement_t), placement_t = IMAGE t's matrix "
                 "without its pixel scale, pixel_fix = image_affine @ diag(sx / mx, sy / my, 1, 1) (the identity "
                 "unless --calibration or --pixel-spacing sets the spacing; docs/live.md)",
        "trajectories": {
            "trajectory_live.csv": "causal: the poses sent live as TRANSFORM messages, each from the frames "
                                   "received up to it",
            "trajectory.csv": "offline: re-estimated over the whole sweep after the stream (every window, "
                              "overlapping estimates averaged), anchored at the same first pose",
            "trajectory.igs.mha": "the received frames (on the 0..255 scale, as dc2 reconstruct writes them) "
                                  "with the offline trajectory"},
    }


def _write(stream: _Stream, tracker: CausalTracker, opts, *, out_dir: Path, where, reason, message, error,
           progress) -> LiveResult:
    """Reconstruct the received frames offline into ``out_dir`` (the outputs of ``dc2 reconstruct``, plus
    ``trajectory_live.csv`` and ``report["live"]``); when that is impossible, keep the frames in
    ``received.igs.mha`` with the live trajectory, and say why."""
    from .io import write_plus_metafile
    from .io.outputs import OutputDir
    from .io.read import to_bmode_scale
    from .pipeline import reconstruct
    from .report import write_trajectory_csv
    from .sweep import Sweep

    world0 = LPS_TO_RAS @ stream.placement0
    live_poses = world0 @ np.stack(stream.poses)
    geom = stream.geometry
    sweep = Sweep(frames=np.stack(stream.frames), spacing=geom.spacing, poses=live_poses,
                  timestamps=np.asarray(stream.timestamps), name="live", meta=dict(geom.meta),
                  image_affine=geom.image_affine)
    live = _live_section(stream, tracker, where, reason, message)
    causal = None
    if stream.sensor is not None:
        t = stream.tilt
        causal = {"frames_scaled": t.frames_scaled, "tilt_scale_last": round(t.k, 4),
                  "frames_without_reading": t.frames_without_reading, "readings_left_out": t.readings_left_out}
        live["orientation_sensor"] = {"device": stream.sensor, "readings": len(stream.sensor_readings),
                                      "causal": causal}
    result = LiveResult(frames=len(stream.frames), transforms_sent=stream.sent, stopped=reason, message=message,
                        error=error)
    with OutputDir(out_dir, overwrite=opts.overwrite) as stage:
        sensor_warnings = []
        try:
            if stream.sensor is not None:
                sweep.meta["orientation_sensor"], live["orientation_sensor"], sensor_warnings = _sensor_readings(stream)
                live["orientation_sensor"]["causal"] = causal
                for w in sensor_warnings:
                    progress.message(f"warning: {w}")
            # the sweep carries the calibration's spacing and residual already (a Sweep refuses calibration=)
            # the whole sweep on the 0..255 scale, as read_sweep brings a file to it (report.json intensity)
            rec = reconstruct(to_bmode_scale(sweep), opts.with_(anchor="first-pose", evaluate=False, overwrite=False,
                                                                calibration=None, pixel_spacing=None),
                              masks=None, out_dir=stage / "offline", progress=progress)
        except Exception as e:  # noqa: BLE001 - too few frames, no fan, a sensor without readings, or a bug: keep
            rec = None          # what arrived whatever went wrong, it cannot be streamed again
            what = str(e) if isinstance(e, DC2Error) else f"{type(e).__name__}: {e}"
            note = (f"the offline reconstruction of the {sweep.n_frames} received frames failed ({what}); they are "
                    "kept in received.igs.mha")
            result.error, result.message = True, f"{message}; {note}"
            shutil.rmtree(stage / "offline", ignore_errors=True)
            o = sweep.meta.get("orientation_sensor")
            readings = None
            if o is not None:  # the sensor's paired readings go with them (INVALID where a frame has none)
                readings = np.full((sweep.n_frames, 4, 4), np.nan)
                readings[o["ok"]] = np.eye(4)
                readings[o["ok"], :3, :3] = o["rotations"][o["ok"]]
            write_plus_metafile(sweep.with_(masks=None), stage / "received.igs.mha",
                                transforms=None if readings is None else {stream.sensor: readings})
            report = {"command": "live", "input": sweep.meta["source"], "frames": sweep.n_frames,
                      "frame_shape": list(sweep.shape), "pixel_spacing_mm": list(sweep.spacing),
                      "calibration": sweep.meta.get("calibration"), "warnings": [],
                      "reconstruction": None, "error": note,
                      "files": {"received_metafile": "received.igs.mha"}}
            live["trajectories"] = {"trajectory_live.csv": live["trajectories"]["trajectory_live.csv"],
                                    "received.igs.mha": "the received frames, as received, with the live "
                                                        "trajectory" + ("" if readings is None else
                                                                        f" and the readings of {stream.sensor}")}
        if rec is not None:
            for f in sorted((stage / "offline").iterdir()):
                f.rename(stage / f.name)
            (stage / "offline").rmdir()
            report = json.loads((stage / "report.json").read_text())
            report["command"] = "live"
        report["warnings"] = list(geom.warnings) + list(stream.scale.warnings) + sensor_warnings + report["warnings"]
        write_trajectory_csv(live_poses, stage / "trajectory_live.csv")
        report["files"]["trajectory_live_csv"] = "trajectory_live.csv"
        report["live"] = live
        (stage / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    result.out_dir, result.report = out_dir, report
    return result
