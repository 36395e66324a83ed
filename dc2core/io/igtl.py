"""OpenIGTLink client connection and IMAGE geometry (used by ``dc2 live``, docs/live.md).

pyigtl (the Slicer community's OpenIGTLink library) encodes and decodes every message; this
module only owns the socket, so that every message is kept in order and a server closing the
connection is noticed (see :class:`IGTLConnection`).

Convention: OpenIGTLink matrices are RAS; an IMAGE's ``ijk_to_world`` matrix carries the pixel
scale and orientation (:func:`image_geometry`).
"""
from __future__ import annotations

import contextlib
import queue
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..errors import StreamError

__all__ = ["IGTLConnection", "Received", "image_geometry", "HEADER_BYTES", "MAX_BODY_BYTES"]

HEADER_BYTES = 58  # OpenIGTLink header (versions 1 and 2)
MAX_BODY_BYTES = 1 << 30


@dataclass
class Received:
    """One item from the connection: a decoded message, or what happened instead.

    kind: "message" (``message`` is a pyigtl message), "unknown" (a type pyigtl does not decode),
    "bad" (undecodable body), "closed" (the server closed), "error" (the connection failed).
    arrival: ``time.perf_counter()`` when the message's last byte was read.
    """

    kind: str
    arrival: float
    message: object = None
    type_name: str = ""
    device: str = ""
    text: str = ""


class IGTLConnection:
    """A client connection to an OpenIGTLink server; every message is kept, in order.

    pyigtl's ``OpenIGTLinkClient`` keeps only the latest message of each device (frames are lost
    while the caller computes) and does not notice a server closing the connection, so the socket
    is read here, and pyigtl (``MessageBase.parse_header`` / ``create_message`` / ``unpack`` /
    ``pack``) encodes and decodes the messages. A reader thread puts :class:`Received` items on
    a queue; :meth:`send` writes from the caller's thread.

    Raises:
        StreamError: no server accepted the connection within ``timeout`` s (refused connections
            are retried until then: the server may still be starting).
    """

    def __init__(self, host: str, port: int, *, timeout: float, cancel: threading.Event | None = None):
        self.host, self.port = host, int(port)
        deadline = time.monotonic() + timeout
        last = None
        while True:
            if cancel is not None and cancel.is_set():
                raise StreamError(f"stopped before a server answered at {host}:{port}: nothing written")
            try:
                self.sock = socket.create_connection((host, self.port), timeout=max(0.05, deadline - time.monotonic()))
                break
            except OSError as e:
                last = e
                if time.monotonic() + 0.1 >= deadline:
                    raise StreamError(f"no OpenIGTLink server answered at {host}:{port} within {timeout:g} s ({last}); "
                                    "start PLUS Server or Slicer's OpenIGTLinkIF in server mode, or check "
                                    "--host/--port") from None
                time.sleep(0.1)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.2)
        self.items: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, name="dc2-igtl-reader", daemon=True)
        self._reader.start()

    def _recv_exact(self, n: int, *, at_boundary: bool):
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            if self._stop.is_set():
                return None
            try:
                k = self.sock.recv_into(view[got:], n - got)
            except socket.timeout:
                continue
            if k == 0:
                raise EOFError("closed" if at_boundary and got == 0 else "closed in the middle of a message")
            got += k
        return bytes(buf)

    def _read_loop(self) -> None:
        from pyigtl import MessageBase

        put = self.items.put
        try:
            while not self._stop.is_set():
                header = self._recv_exact(HEADER_BYTES, at_boundary=True)
                if header is None:
                    return
                fields = MessageBase.parse_header(header)
                if fields["body_size"] > MAX_BODY_BYTES:
                    raise OSError(f"a {fields['message_type']} message announces {fields['body_size']} bytes "
                                  f"(more than {MAX_BODY_BYTES}): not an OpenIGTLink stream?")
                body = self._recv_exact(fields["body_size"], at_boundary=False)
                if body is None:
                    return
                arrival = time.perf_counter()
                typ, dev = fields["message_type"], fields["device_name"]
                msg = MessageBase.create_message(typ)
                if msg is None:
                    put(Received("unknown", arrival, type_name=typ, device=dev))
                    continue
                try:
                    msg.unpack(fields, body)
                except Exception as e:  # noqa: BLE001 - pyigtl raises anything on a malformed body
                    put(Received("bad", arrival, type_name=typ, device=dev, text=f"{type(e).__name__}: {e}"))
                    continue
                put(Received("message", arrival, message=msg, type_name=typ, device=dev))
        except EOFError as e:
            put(Received("closed", time.perf_counter(), text=str(e)))
        except (OSError, UnicodeDecodeError, struct.error) as e:
            put(Received("error", time.perf_counter(), text=str(e)))

    def get(self, timeout: float):
        """The next :class:`Received`, or None after ``timeout`` s (0: do not wait)."""
        try:
            return self.items.get(timeout=timeout) if timeout > 0 else self.items.get_nowait()
        except queue.Empty:
            return None

    def send(self, message) -> None:
        """Write one pyigtl message (OSError when the connection is gone)."""
        data = message.pack()
        with self._send_lock:
            self.sock.sendall(data)

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self._reader.join(timeout=2.0)
        self.sock.close()


# -- geometry of one IMAGE message --------------------------------------------------------------

def image_geometry(message, *, device: str):
    """(frame (H, W), spacing (sx, sy) mm, placement (4, 4) image frame -> RAS) of an IMAGE.

    pyigtl's ``message.image`` is (k, j, i[, components]): one slice (k = 1) of H rows (j) and W
    columns (i); colour frames (3 or 4 components) become grey as in every file reader (BT.601
    luma of the first three, :func:`dc2core.io._common.to_gray`), other vectors keep their first
    component. The frame is uint8 for 8-bit IMAGEs, float32 (the values unchanged) for any other
    scalar type: :class:`dc2core.live_input.StreamScale` brings those to the 0..255 B-mode scale.

    Raises:
        StreamError: not one 2D slice, NaN or infinite pixels, or a matrix that is not a scaled rotation
            of the plane.
    """
    from ._common import to_gray

    img = np.asarray(message.image)
    if img.ndim not in (3, 4) or img.shape[0] != 1 or min(img.shape[1:3]) < 2:
        raise StreamError(f"the IMAGE of device '{device}' has shape {tuple(img.shape)} (k, j, i): "
                        "dc2 live takes 2D frames (k = 1, at least 2 x 2 pixels)")
    img = img[0]
    if img.ndim == 3:
        img = to_gray(img) if img.shape[-1] >= 3 else img[..., 0]
    frame = img if img.dtype == np.uint8 else img.astype(np.float32)
    if frame.dtype != np.uint8 and not np.isfinite(frame).all():
        raise StreamError(f"the IMAGE of device '{device}' has NaN or infinite pixels")
    a = np.asarray(message.ijk_to_world_matrix, dtype=np.float64)
    cols = a[:3, :2]
    spacing = np.linalg.norm(cols, axis=0)
    if a.shape != (4, 4) or not np.isfinite(a).all() or not (spacing > 0).all():
        raise StreamError(f"the IMAGE of device '{device}' has an unusable matrix (its pixel columns/rows have "
                        f"lengths {spacing.round(6).tolist()} mm)")
    u, v = cols[:, 0] / spacing[0], cols[:, 1] / spacing[1]
    if abs(float(u @ v)) > 1e-3:
        raise StreamError(f"the IMAGE of device '{device}' has a sheared matrix (pixel rows and columns at "
                        f"{np.degrees(np.arccos(np.clip(u @ v, -1, 1))):.2f} deg, expected 90)")
    from ..geometry import orthonormalize

    placement = np.eye(4)
    placement[:3, :3] = orthonormalize(np.column_stack([u, v, np.cross(u, v)]))
    placement[:3, 3] = a[:3, 3]
    return frame, (float(spacing[0]), float(spacing[1])), placement
