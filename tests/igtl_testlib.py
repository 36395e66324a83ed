"""A real pyigtl OpenIGTLink server in the test process, for the tests of `dc2 live` (tests/test_live.py)
and of SlicerDC2's Live mode (tests/slicer/test_slicer_live.py). 127.0.0.1 only; every loop is
bounded in count and time. Import it after ``pytest.importorskip("pyigtl")``."""
import contextlib
import signal
import socket
import time

import numpy as np
import pyigtl

FPS = 30.0


class _Recorder(dict):
    """pyigtl keeps the latest message per device in this dict: record every one, in order."""

    def __init__(self):
        super().__init__()
        self.log = []

    def __setitem__(self, key, value):
        self.log.append(value)
        super().__setitem__(key, value)


class Server:
    def __init__(self):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        self.srv = pyigtl.OpenIGTLinkServer(port=self.port, local_server=True)
        for s, h in previous.items():  # pyigtl installs its own handlers: keep pytest's
            signal.signal(s, h)
        self.received = _Recorder()
        self.srv.incoming_messages = self.received

    def wait_connected(self, proc, timeout=120.0):
        """Wait for ``proc`` (a ``subprocess.Popen``, or SlicerDC2Lib's ``DC2Process``) to connect."""
        end = time.monotonic() + timeout
        while not self.srv.is_connected():
            if hasattr(proc, "communicate"):
                assert proc.poll() is None, proc.communicate(timeout=5)
            else:
                assert proc.running(), proc.result().stderr_tail
            assert time.monotonic() < end, "dc2 live did not connect"
            time.sleep(0.02)

    def send(self, msg):
        self.srv.send_message(msg, wait=False)
        end = time.monotonic() + 2.0
        while self.srv.outgoing_messages and time.monotonic() < end:
            time.sleep(0.001)

    def transforms(self, device="DC2ImageToReference"):
        return [m for m in list(self.received.log) if m.message_type == "TRANSFORM" and m.device_name == device]

    def wait_transforms(self, n, timeout=10.0):
        end = time.monotonic() + timeout
        while len(self.transforms()) < n and time.monotonic() < end:
            time.sleep(0.005)
        return self.transforms()

    def close(self):
        self.srv.stop()


@contextlib.contextmanager
def server():
    s = Server()
    try:
        yield s
    finally:
        s.close()


def image(frame, a, k):
    return pyigtl.ImageMessage(np.ascontiguousarray(frame[None]), ijk_to_world_matrix=a, device_name="Image_Reference",
                               timestamp=1000.0 + k / FPS)


def stream(srv, frames, matrices, *, extra=None, until=None):
    """Send the frames at 30 frames/s (``extra(k)``: messages to send after frame k); stop early when ``until()``."""
    t0 = time.perf_counter()
    for k, (f, a) in enumerate(zip(frames, matrices)):
        time.sleep(max(0.0, t0 + k / FPS - time.perf_counter()))
        srv.send(image(f, a, k))
        for m in (extra(k) if extra else ()):
            srv.send(m)
        if until is not None and until():
            return k + 1
    return len(frames)
