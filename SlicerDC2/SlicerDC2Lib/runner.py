"""Run ``python -m dc2core <command>`` in a separate process, with progress and cancel.

The Slicer module never imports torch: it writes the frames to a temporary file,
starts ``python -m dc2core reconstruct INPUT --out DIR --progress-format jsonl``
in a child process, reads the JSON lines the child prints on stderr (see
``dc2core/progress.py``) and reads the output folder back when the child exits.

Nothing here imports Slicer, Qt, torch or the heavy parts of dc2core: the option
names, rules and flags come from :mod:`dc2core.options` (pure Python, the same module
the ``dc2`` command line is built from), so the module and the command cannot
disagree. It is tested with plain pytest against the real ``dc2`` command
(``tests/slicer/``).

Protocol (one JSON object per stderr line; any other line is kept as text)::

    {"event": "stage", "stage": "infer", "total": 40}
    {"event": "progress", "stage": "infer", "done": 12, "total": 40}
    {"event": "message", "text": "..."}
    {"event": "done", "out": "...", "frames": 120, ...}   (the run's summary, last)
"""
from __future__ import annotations

import collections
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from dc2core import options as dc2_options

#: Devices the module offers: dc2's own (``auto``, dc2's default, uses CUDA where torch sees it).
DEVICES = dc2_options.DEVICES

#: How long a cancelled child may take to exit after SIGTERM before it is killed, s.
TERMINATE_GRACE_S = 5.0

#: Lines of non-JSON stderr kept to explain a failure.
STDERR_TAIL_LINES = 40


def given_path(path) -> bool:
    """Whether a parameter node's path field holds a path (Slicer keeps an unset one as "" or ".")."""
    return path is not None and str(path) not in ("", ".")


@dataclass(frozen=True)
class DC2Options:
    """What the user chose; turned into ``dc2`` flags by :func:`build_command`.

    Attributes:
        command: the ``dc2`` subcommand (``reconstruct``; tests use ``compound``).
        model: motion estimator file (.safetensors network or .json estimator); ``None`` = the default
            (the bundled DC2-Net with registration in-plane).
        calibration: Image->Probe calibration of an input file (``--calibration``); ``None`` = none.
        masks: a mask file for the input; ``None`` = dc2's own ``NAME_mask`` lookup.
        pixel_spacing: (sx, sy) mm for inputs that do not carry it (video, PNG folder).
        voxel_size: output voxel size, mm; ``None`` = dc2's default.
        stride: sliding-window stride, frames; ``None`` = dc2's default.
        sweep_angle: the sweep's whole rotation (deg), known from outside the images (a stepper's
            dial, an orientation sensor), ``--sweep-angle``; ``None`` = not known.
        orientation_sensor: the transform name of an orientation sensor the input file recorded
            (``OrientationSensorToTracker``), ``--orientation-sensor``; ``None`` = none.
        device: one of :data:`DEVICES`.
        segmentation: False passes ``--no-segmentation``.
        overwrite: pass ``--overwrite`` (replace an existing output folder).
        extra_args: further flags, appended as given.
    """

    command: str = "reconstruct"
    model: Path | None = None
    calibration: Path | None = None
    masks: Path | None = None
    pixel_spacing: tuple[float, float] | None = None
    voxel_size: float | None = None
    stride: int | None = None
    sweep_angle: float | None = None
    orientation_sensor: str | None = None
    device: str = "auto"
    segmentation: bool = True
    overwrite: bool = False
    extra_args: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.command or not self.command.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"dc2 command must be a subcommand name such as 'reconstruct', got {self.command!r}")
        # dc2's own rules (dc2core.options), so the module refuses exactly what `dc2` would.
        kw = {"device": self.device, "voxel_mm": self.voxel_size, "stride": self.stride,
              "pixel_spacing": self.pixel_spacing, "sweep_angle_deg": self.sweep_angle}
        if self.orientation_sensor is not None and self.sweep_angle is not None:
            raise ValueError("give the sweep angle or an orientation sensor to read it from, not both")
        try:
            dc2_options.Options(**{k: v for k, v in kw.items() if v is not None})
        except ValueError as e:
            raise ValueError(str(e)) from None


def _flag(name: str) -> str:
    """The ``dc2`` flag of a :class:`dc2core.options.Options` field."""
    from dataclasses import fields

    return next(f.metadata["flag"] for f in fields(dc2_options.Options) if f.name == name)


def build_command(input_path: str | Path, out_dir: str | Path, options: DC2Options = DC2Options(),
                  *, python: str | Path | None = None) -> list[str]:
    """The argument list for ``python -m dc2core <command> INPUT --out DIR --progress-format jsonl ...``.

    ``python`` defaults to the running interpreter; in Slicer the module passes
    ``PythonSlicer`` (Slicer's own Python, where dc2core is pip-installed).
    """
    return [str(python or sys.executable), "-m", "dc2core", options.command, str(input_path),
            "--out", str(out_dir), "--progress-format", "jsonl"] + option_flags(options)


def option_flags(options: DC2Options) -> list[str]:
    """The ``dc2`` flags of ``options`` (everything after the input and output), in a fixed order."""
    cmd = []
    if options.masks is not None:
        cmd += ["--masks", str(options.masks)]
    if options.pixel_spacing is not None:
        cmd += [_flag("pixel_spacing"), *(repr(float(v)) for v in options.pixel_spacing)]
    if options.model is not None:
        cmd += [_flag("model"), str(options.model)]
    if options.calibration is not None:
        cmd += [_flag("calibration"), str(options.calibration)]
    if options.voxel_size is not None:
        cmd += [_flag("voxel_mm"), repr(float(options.voxel_size))]
    if options.stride is not None:
        cmd += [_flag("stride"), str(int(options.stride))]
    if options.sweep_angle is not None:
        cmd += [_flag("sweep_angle_deg"), repr(float(options.sweep_angle))]
    if options.orientation_sensor is not None:
        cmd += [_flag("orientation_sensor"), str(options.orientation_sensor)]
    cmd += [_flag("device"), options.device]  # explicit, so a log shows where the network ran
    if not options.segmentation:
        cmd.append("--no-segmentation")
    if options.overwrite:
        cmd.append("--overwrite")
    return cmd + list(options.extra_args)


@dataclass(frozen=True)
class ProgressEvent:
    """One line of the child's stderr.

    ``kind`` is ``stage``, ``progress``, ``message``, ``done`` (the summary, in
    ``data``; so are a stage or progress event's further fields, e.g. ``latency_ms``) or ``text`` (a line that is not a JSON event, e.g. ``dc2: error: ...``
    or a Python traceback).
    """

    kind: str
    stage: str = ""
    done: int | None = None
    total: int | None = None
    text: str = ""
    data: dict = field(default_factory=dict)

    @property
    def fraction(self) -> float | None:
        """done / total in [0, 1] for a progress event, else ``None``."""
        if self.kind != "progress" or not self.total:
            return None
        return min(max(self.done / self.total, 0.0), 1.0)


def parse_progress_line(line: str) -> ProgressEvent | None:
    """Parse one stderr line; ``None`` for a blank line. Never raises."""
    line = line.rstrip("\r\n")
    if not line.strip():
        return None
    try:
        obj = json.loads(line)
    except ValueError:
        obj = None
    if not isinstance(obj, dict) or obj.get("event") not in ("stage", "progress", "message", "done"):
        return ProgressEvent("text", text=line)
    kind = obj["event"]
    if kind == "done":
        return ProgressEvent("done", data={k: v for k, v in obj.items() if k != "event"})
    if kind == "message":
        return ProgressEvent("message", stage=str(obj.get("stage", "")), text=str(obj.get("text", "")))

    def _int(v):
        try:
            return None if v is None else int(v)
        except (TypeError, ValueError):
            return None

    extra = {k: v for k, v in obj.items() if k not in ("event", "stage", "done", "total")}
    return ProgressEvent(kind, stage=str(obj.get("stage", "")), done=_int(obj.get("done")), total=_int(obj.get("total")),
                         data=extra)


@dataclass
class RunResult:
    """How the child ended. ``returncode`` 0 = success, 2 = a dc2 user error."""

    returncode: int | None
    cancelled: bool
    command: list[str]
    out_dir: Path
    messages: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    stderr_tail: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.cancelled

    def error_text(self) -> str:
        """A short explanation for the user: dc2's own error line if there is one."""
        if self.cancelled:
            return "cancelled by the user"
        errors = [line for line in self.stderr_tail if line.startswith("dc2: error:")]
        if errors:
            return errors[-1][len("dc2: error:"):].strip()
        tail = "\n".join(self.stderr_tail[-10:])
        return f"dc2 exited with code {self.returncode}" + (f":\n{tail}" if tail else "")


class DC2Process:
    """A running ``dc2`` child. Poll it from a GUI timer, or :meth:`wait` for it.

    Example (Slicer's Python console or plain Python)::

        proc = DC2Process(build_command("sweep.igs.mha", "/tmp/out", DC2Options()))
        result = proc.wait(on_event=print)
    """

    def __init__(self, command: Sequence[str], *, out_dir: str | Path | None = None,
                 env: dict[str, str] | None = None, cwd: str | Path | None = None):
        self.command = [str(c) for c in command]
        if out_dir is None:
            out_dir = self.command[self.command.index("--out") + 1] if "--out" in self.command else "."
        self.out_dir = Path(out_dir)
        child_env = dict(os.environ if env is None else env)
        child_env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        child_env["PYTHONUNBUFFERED"] = "1"
        kwargs = {}
        if os.name == "posix":
            kwargs["start_new_session"] = True  # so cancel reaches dc2's own workers too
        else:
            kwargs["creationflags"] = getattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0)
        self._t0 = time.monotonic()
        try:
            self._proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, env=child_env, cwd=cwd, text=True,
                                          encoding="utf-8", errors="replace", bufsize=1, **kwargs)
        except OSError as e:
            raise RuntimeError(f"cannot start {self.command[0]!r}: {e}") from e
        self._events: queue.Queue[ProgressEvent] = queue.Queue()
        self._tail: collections.deque[str] = collections.deque(maxlen=STDERR_TAIL_LINES)
        self._messages: list[str] = []
        self._summary: dict = {}
        self._stdout: list[str] = []
        self._cancelled = False
        self._readers = [threading.Thread(target=self._read_stderr, daemon=True),
                         threading.Thread(target=self._read_stdout, daemon=True)]
        for t in self._readers:
            t.start()

    def _read_stderr(self):
        for line in self._proc.stderr:
            event = parse_progress_line(line)
            if event is None:
                continue
            self._on_event(event)
            if event.kind == "text":
                self._tail.append(event.text)
            elif event.kind == "message":
                self._messages.append(event.text)
            elif event.kind == "done":
                self._summary = dict(event.data)
            self._events.put(event)
        self._proc.stderr.close()

    def _on_event(self, event: ProgressEvent) -> None:
        """Called by the reader thread for every event as it arrives (before it is queued)."""

    def _read_stdout(self):
        for line in self._proc.stdout:
            self._stdout.append(line.rstrip("\n"))
        self._proc.stdout.close()

    @property
    def pid(self) -> int:
        return self._proc.pid

    def running(self) -> bool:
        """True while the child runs, or anything it started still holds its stderr open: Slicer's
        ``PythonSlicer`` is a launcher whose own child is the real Python, which may outlive it."""
        return self._proc.poll() is None or self._readers[0].is_alive()

    def events(self) -> list[ProgressEvent]:
        """The events read since the last call (non-blocking)."""
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    def cancel(self) -> None:
        """Terminate the child (its whole process group): SIGTERM, then SIGKILL after a grace period."""
        if not self.running():
            return
        self._cancelled = True
        self._signal(signal.SIGTERM if os.name == "posix" else None)
        if not self._wait_exit(TERMINATE_GRACE_S):
            self._signal(signal.SIGKILL if os.name == "posix" else None, kill=True)
            self._wait_exit(TERMINATE_GRACE_S)

    def _wait_exit(self, seconds: float) -> bool:
        """Wait up to ``seconds`` for :meth:`running` to turn False; True if it did."""
        deadline = time.monotonic() + seconds
        while self.running():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def _signal(self, sig, kill: bool = False):
        try:
            if os.name == "posix":
                os.killpg(self._proc.pid, sig)  # its own session's group (start_new_session): pgid == pid
            elif kill:
                self._proc.kill()
            else:
                self._proc.terminate()
        except (ProcessLookupError, PermissionError):
            pass

    def result(self) -> RunResult:
        """The outcome; call after the child has exited."""
        for t in self._readers:
            t.join(timeout=5)
        return RunResult(returncode=self._proc.poll(), cancelled=self._cancelled, command=self.command,
                         out_dir=self.out_dir, messages=list(self._messages), summary=dict(self._summary),
                         stderr_tail=list(self._tail),
                         seconds=time.monotonic() - self._t0)

    def wait(self, *, on_event: Callable[[ProgressEvent], None] | None = None,
             should_cancel: Callable[[], bool] | None = None, timeout: float | None = None,
             poll_s: float = 0.05) -> RunResult:
        """Block until the child exits, calling ``on_event`` for each event.

        ``should_cancel()`` returning True (or ``timeout`` seconds passing) cancels it.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            done = not self.running()
            if done:
                for t in self._readers:
                    t.join(timeout=5)
            for event in self.events():
                if on_event is not None:
                    on_event(event)
            if done:
                return self.result()
            if (should_cancel is not None and should_cancel()) or (deadline is not None and time.monotonic() > deadline):
                self.cancel()
            time.sleep(poll_s)
