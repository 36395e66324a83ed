"""The module's Live mode: ``dc2 live`` against an OpenIGTLinkIF connector of the scene.

``dc2 live`` (docs/live.md) is an OpenIGTLink *client*: it reads IMAGE messages, answers each
with a TRANSFORM (the frame's pose) and, when stopped, writes what ``dc2 reconstruct`` writes.
Which server it connects to follows from the connector (``vtkMRMLIGTLConnectorNode``):

- **server** connector (Slicer listens on a port): ``dc2 live`` connects to
  ``127.0.0.1:PORT``. Slicer sends it the connector's outgoing image node (the IMAGE device
  name is the node's name) and receives the TRANSFORMs as a linear transform node named after
  the transform device; :func:`nodes.attach_pose_transform` makes it the image node's parent, so the
  slice moves as the estimate says. The only setup in which the live poses reach Slicer.
- **client** connector (Slicer connects to a server, e.g. PLUS Server): ``dc2 live`` connects
  to the same ``HOST:PORT`` as a second client (PLUS Server streams to every client). Its
  TRANSFORMs go to that server, which does not pass them on (PLUS Server logs a warning per
  message and drops it): the image does not move live; the reconstruction is loaded at the end.

:class:`LiveProcess` runs the command through :class:`runner.DC2Process` (JSON-lines progress);
:meth:`LiveProcess.request_stop` sends SIGINT, on which ``dc2 live`` answers what already
arrived and writes its outputs (``cancel`` discards them). Pure Python (the MRML part is in
:mod:`.nodes`); tested without Slicer (``tests/slicer/``).
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from dc2core.errors import StreamError

from . import nodes, runner

#: The stage dc2 live announces once its SIGINT handler is in place (dc2core.live.STOP_READY_STAGE;
#: not imported from there, which loads numpy; a test checks the two agree).
STOP_READY_STAGE = "connect"

#: dc2 live's default device names (``dc2core.live``; checked equal by the tests).
IMAGE_DEVICE = "Image_Reference"
TRANSFORM_DEVICE = "DC2ImageToReference"
#: OpenIGTLink device names are at most 20 bytes (the header's device-name field).
MAX_DEVICE_NAME = 20
#: ``vtkMRMLIGTLConnectorNode``'s ``TypeServer`` / ``TypeClient`` (``TypeNotDefined`` = 0) and ``StateOff``.
SERVER, CLIENT = "server", "client"
CONNECTOR_TYPES = {1: SERVER, 2: CLIENT}
STATE_OFF = 0


@dataclass(frozen=True)
class LiveTarget:
    """Where ``dc2 live`` connects, from a connector's settings.

    Attributes:
        connector: the connector node's name (for messages).
        mode: :data:`SERVER` or :data:`CLIENT` (the connector's type).
        host, port: the OpenIGTLink server ``dc2 live`` connects to.
        outgoing: names of the nodes a server connector sends (its IMAGE device names); ``None``: unknown.
    """

    connector: str
    mode: str
    host: str
    port: int
    outgoing: tuple[str, ...] | None = None

    @property
    def poses_reach_slicer(self) -> bool:
        """True when the TRANSFORMs arrive in Slicer (a server connector)."""
        return self.mode == SERVER

    def note(self, transform_device: str = TRANSFORM_DEVICE) -> str:
        """One paragraph for the user: where dc2 live connects and where its poses go."""
        if self.poses_reach_slicer:
            return (f"dc2 live connects to {self.host}:{self.port}, the server of connector '{self.connector}'; its "
                    f"poses arrive as the transform node '{transform_device}', made the parent transform of the "
                    "image node when both exist.")
        return (f"dc2 live connects to {self.host}:{self.port} as a second client of the server connector "
                f"'{self.connector}' connects to (PLUS Server serves several clients). Its poses go to that server, "
                "which does not pass them on to Slicer: the image does not move live; the reconstruction is loaded "
                "when dc2 live stops. For live poses in Slicer, use a server connector (docs/slicer.md, Live).")


def live_target(connector_type, port, hostname: str = "", *, name: str = "OpenIGTLinkIF connector",
                active: bool = True, outgoing: Sequence[str] | None = None) -> LiveTarget:
    """A connector's settings -> the :class:`LiveTarget` of ``dc2 live``.

    Args:
        connector_type: ``vtkMRMLIGTLConnectorNode.GetType()`` (1 server, 2 client) or ``"server"`` / ``"client"``.
        port: ``GetServerPort()``: the port a server listens on, or a client connects to.
        hostname: ``GetServerHostname()``: the server a client connects to (ignored for a server).
        name: the connector's name, for messages.
        active: False when the connector is off (``GetState() == StateOff``): refused for a server,
            which then listens on nothing; a client's state does not matter to dc2 live.
        outgoing: names of the nodes a server connector sends, if known.

    Raises:
        StreamError: no type, a port outside 1-65535, an inactive server, a client without a hostname.
    """
    mode = CONNECTOR_TYPES.get(connector_type, connector_type if connector_type in (SERVER, CLIENT) else None)
    where = f"OpenIGTLinkIF connector '{name}'"
    if mode is None:
        raise StreamError(f"{where}: expected a Server or Client connector, found type {connector_type!r} (not set)")
    try:
        port_number = int(port)
        valid = port_number == port and 1 <= port_number <= 65535
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise StreamError(f"{where}: expected a port between 1 and 65535, found {port!r}")
    if mode == SERVER:
        if not active:
            raise StreamError(f"{where}: a server on port {port_number} that is not active, so nothing listens there; "
                              "activate it (OpenIGTLinkIF: Active), then start Live")
        return LiveTarget(name, SERVER, "127.0.0.1", port_number, None if outgoing is None else tuple(outgoing))
    host = (hostname or "").strip()
    if not host:
        raise StreamError(f"{where}: a client connector, expected the hostname of the server it connects to, "
                          "found none")
    return LiveTarget(name, CLIENT, host, port_number)


def target_from_connector(node) -> LiveTarget:
    """:func:`live_target` of a ``vtkMRMLIGTLConnectorNode`` (reads its getters; needs no Slicer import)."""
    outgoing = [node.GetOutgoingMRMLNode(i).GetName() for i in range(node.GetNumberOfOutgoingMRMLNodes())]
    return live_target(node.GetType(), node.GetServerPort(), node.GetServerHostname() or "", name=node.GetName(),
                       active=node.GetState() != STATE_OFF, outgoing=outgoing)


@dataclass(frozen=True)
class LiveOptions:
    """What the user chose for ``dc2 live``; turned into flags by :func:`build_live_command`.

    Attributes:
        image_device: the IMAGE messages read (in Slicer: the outgoing image node's name).
        transform_device: the name of the TRANSFORMs sent back (the transform node Slicer makes).
        frames: stop after this many frames; ``None``: until stopped, the server closes, or ``timeout``.
        timeout: s to wait for the server, the first IMAGE and between IMAGEs; ``None``: dc2's default.
        model, calibration, pixel_spacing (sx, sy mm), voxel_size (mm), device, segmentation, overwrite:
            as for ``dc2 reconstruct`` (:class:`runner.DC2Options`).
        sweep_angle, orientation_sensor: the sweep's angle (deg), or the device name of an orientation
            sensor's TRANSFORMs in the stream (``OrientationSensorToTracker``), for the offline pass.
        extra_args: further flags, appended as given.
    """

    image_device: str = IMAGE_DEVICE
    transform_device: str = TRANSFORM_DEVICE
    frames: int | None = None
    timeout: float | None = None
    model: Path | None = None
    calibration: Path | None = None
    pixel_spacing: tuple[float, float] | None = None
    voxel_size: float | None = None
    device: str = "auto"
    segmentation: bool = True
    overwrite: bool = False
    extra_args: tuple[str, ...] = ()
    sweep_angle: float | None = None
    orientation_sensor: str | None = None

    def __post_init__(self):
        for what, value in (("image device", self.image_device), ("transform device", self.transform_device)):
            if not isinstance(value, str) or not value.strip() or len(value.encode("utf-8")) > MAX_DEVICE_NAME:
                raise ValueError(f"{what} name: expected 1 to {MAX_DEVICE_NAME} bytes (an OpenIGTLink device name), "
                                 f"found {value!r}")
        if self.image_device == self.transform_device:
            raise ValueError(f"the image and transform devices must differ, both are {self.image_device!r}")
        if self.frames is not None and (not isinstance(self.frames, int) or self.frames < 1):
            raise ValueError(f"frames: expected a whole number >= 1 (or None: until stopped), found {self.frames!r}")
        if self.timeout is not None and not self.timeout > 0:
            raise ValueError(f"timeout: expected seconds > 0 (or None: dc2's default), found {self.timeout!r}")
        runner.DC2Options(pixel_spacing=self.pixel_spacing, voxel_size=self.voxel_size, device=self.device,
                          sweep_angle=self.sweep_angle, orientation_sensor=self.orientation_sensor)


def build_live_command(target: LiveTarget, out_dir: str | Path, options: LiveOptions = LiveOptions(), *,
                       python: str | Path | None = None) -> list[str]:
    """``python -m dc2core live --host H --port P --out DIR --progress-format jsonl ...``.

    Raises:
        StreamError: a server connector that does not send a node named ``options.image_device``
            (dc2 live would wait for an IMAGE that never comes).
    """
    if target.mode == SERVER and target.outgoing is not None and options.image_device not in target.outgoing:
        sent = ", ".join(f"'{n}'" for n in target.outgoing) or "none"
        raise StreamError(f"OpenIGTLinkIF connector '{target.connector}': expected it to send the image node "
                          f"'{options.image_device}', found outgoing nodes: {sent}; add the ultrasound image node to "
                          "its outgoing nodes (OpenIGTLinkIF: I/O Configuration), or set the image device to one of "
                          "them")
    cmd = [str(python or sys.executable), "-m", "dc2core", "live", "--host", target.host, "--port", str(target.port),
           "--out", str(out_dir), "--progress-format", "jsonl",
           "--image-device", options.image_device, "--transform-device", options.transform_device]
    if options.frames is not None:
        cmd += ["--frames", str(options.frames)]
    if options.timeout is not None:
        cmd += ["--timeout", repr(float(options.timeout))]
    shared = runner.DC2Options(command="live", model=options.model, calibration=options.calibration,
                               pixel_spacing=options.pixel_spacing, voxel_size=options.voxel_size,
                               device=options.device, segmentation=options.segmentation,
                               overwrite=options.overwrite, extra_args=options.extra_args,
                               sweep_angle=options.sweep_angle, orientation_sensor=options.orientation_sensor)
    return cmd + runner.option_flags(shared)


def output_folder(parent: str | Path, *, stamp: str | None = None) -> Path:
    """A new folder name for one run under ``parent``: ``parent/live-YYYYmmdd-HHMMSS`` (``-2``, ... if taken)."""
    base = Path(parent) / f"live-{stamp or time.strftime('%Y%m%d-%H%M%S')}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


class LiveProcess(runner.DC2Process):
    """A running ``dc2 live``; :meth:`request_stop` ends the stream and lets it write its outputs.

    In Slicer the command starts with ``PythonSlicer``, a launcher (CTKAppLauncher) that runs the
    real Python as its child and dies of a SIGINT itself: the stop goes to the process group, the
    run lasts until the real Python closes its stderr (:meth:`runner.DC2Process.running`), and
    :meth:`result` takes dc2 live's own outcome from what it printed.
    """

    stop_requested = False
    _stop_ready = False  # dc2 live said its stop handler is in place (the "connect" stage)
    _resend_stop = False

    def __init__(self, *args, **kwargs):
        # A child inherits an ignored SIGINT (Slicer started as a background job of a script, say):
        # a stop sent before dc2 live installs its own handler is then lost, so it is sent again
        # once dc2 live says the handler is in place. Otherwise a second SIGINT is never sent.
        self._sigint_ignored = os.name == "posix" and signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        self._stop_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def _on_event(self, event: runner.ProgressEvent) -> None:
        if event.kind != "stage" or event.stage != STOP_READY_STAGE:
            return
        with self._stop_lock:
            self._stop_ready = True
            resend, self._resend_stop = self._resend_stop, False
        if resend:
            try:
                os.killpg(self.pid, signal.SIGINT)  # ignored before its handler and after: never a second stop
            except ProcessLookupError:
                pass

    def request_stop(self) -> bool:
        """Send SIGINT to ``dc2 live`` (once): it answers the IMAGEs already read, reconstructs, writes, exits.

        The signal goes to the child's process group (dc2 live, behind a launcher if there is one;
        dc2 live runs no worker processes while it streams). Returns False when it had already
        exited. A second request does nothing (a second SIGINT would abort the writing). Only when
        this process ignores SIGINT (its child then ignores it until dc2 live sets its handler) is
        a stop sent before the ``connect`` stage sent once more when that stage arrives (:meth:`_on_event`).

        Raises:
            RuntimeError: on Windows, where no signal reaches a console-less child without killing it.
        """
        if os.name != "posix":
            raise RuntimeError("stopping dc2 live from the module needs a POSIX system (Linux, macOS); on Windows "
                               "stop the stream instead (deactivate the server connector, or stop PLUS Server): dc2 "
                               "live then writes its outputs and the module loads them, or set Frames beforehand")
        if not self.running():
            return False
        with self._stop_lock:
            if self.stop_requested:
                return True
            self.stop_requested = True
            self._resend_stop = self._sigint_ignored and not self._stop_ready
        try:
            os.killpg(self.pid, signal.SIGINT)  # its own session's group: pgid == pid
        except ProcessLookupError:
            return False
        return True

    def result(self) -> runner.RunResult:
        """As :meth:`runner.DC2Process.result`; when a launcher died of the stop's SIGINT, dc2 live's own
        outcome: its summary came (the ``done`` event), and a ``dc2: error:`` line if it failed (exit 2)."""
        res = super().result()
        if not self.stop_requested or res.returncode == 0:
            return res
        if res.summary and res.returncode == -signal.SIGINT:
            res.returncode = 2 if any(line.startswith("dc2: error:") for line in res.stderr_tail) else 0
        elif not res.summary and (res.returncode == -signal.SIGINT  # before Python, or dc2 live, could handle it
                                  or any("KeyboardInterrupt" in line for line in res.stderr_tail)):
            res.stderr_tail.append("dc2: error: stopped while dc2 live was starting: nothing written")
        return res


def status_text(event: runner.ProgressEvent) -> tuple[str, int | None]:
    """A progress event -> (status line, percent or ``None``) for the panel.

    The ``live`` stage counts frames (``total`` equals ``done`` unless ``--frames`` was given), with
    dc2 live's last latency; other stages are ``stage: done/total``.
    """
    if event.stage != "live":
        return f"{event.stage}: {event.done}/{event.total}", (None if event.fraction is None
                                                             else int(round(100 * event.fraction)))
    latency = event.data.get("latency_ms")
    text = f"live: {event.done} frames" + (f", last pose {latency:.0f} ms after its image"
                                           if isinstance(latency, (int, float)) else "")
    limited = event.total is not None and event.done is not None and event.total > event.done
    return text, (int(round(100 * event.fraction)) if limited and event.fraction is not None else None)


@dataclass
class LiveRun:
    """A started Live run: where ``dc2 live`` connected, what it was asked, the process, and whether
    the live poses are attached to the image node yet (:meth:`attach`)."""

    target: LiveTarget
    options: LiveOptions
    process: LiveProcess
    attached: str = "waiting"

    def note(self) -> str:
        """:meth:`LiveTarget.note` with this run's transform device."""
        return self.target.note(self.options.transform_device)

    def attach(self, scene) -> str | None:
        """Poll :func:`nodes.attach_pose_transform` (server connectors only) until it settles; the note to show, once."""
        if not self.target.poses_reach_slicer or self.attached != "waiting":
            return None
        image, transform = self.options.image_device, self.options.transform_device
        self.attached = nodes.attach_pose_transform(scene, image, transform)
        if self.attached == "attached":
            return f"'{image}' now moves with the live poses (its parent transform is '{transform}')."
        if self.attached == "kept":
            return (f"'{image}' already has a parent transform, left as it is: make '{transform}' its parent to "
                    "see the live poses.")
        return None


def start_live(connector, out_dir: str | Path, options: LiveOptions = LiveOptions(), *,
               python: str | Path | None = None) -> LiveRun:
    """Start ``dc2 live`` against ``connector`` (a ``vtkMRMLIGTLConnectorNode``, or a :class:`LiveTarget`)."""
    if connector is None:
        raise StreamError("Live needs an OpenIGTLinkIF connector (IGT > OpenIGTLinkIF), found none chosen")
    target = connector if isinstance(connector, LiveTarget) else target_from_connector(connector)
    cmd = build_live_command(target, out_dir, options, python=python)
    logging.getLogger(__name__).info("SlicerDC2: running %s", subprocess.list2cmdline(cmd))
    return LiveRun(target, options, LiveProcess(cmd, out_dir=out_dir))
