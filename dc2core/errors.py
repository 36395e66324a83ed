"""Project exceptions.

Every error a user can cause is a :class:`DC2Error` (a ``ValueError``), and its
message names the file (when there is one) and says what was expected and what
was found. The CLI prints ``dc2: error: <message>`` for these and exits 2,
without a traceback.
"""
from __future__ import annotations

from pathlib import Path


class DC2Error(ValueError):
    """Base class of every user-facing DC2 error."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class SweepError(DC2Error):
    """A sweep (frames, poses, masks, spacing) is malformed or inconsistent."""


class FileFormatError(DC2Error):
    """A file cannot be read: wrong format, corrupt, truncated or hostile."""


class GeometryError(DC2Error):
    """A transform or grid is invalid (non-finite, non-rigid, wrong shape)."""


class ModelError(DC2Error):
    """A model checkpoint is corrupt or does not fit the requested input."""


class OutputExistsError(DC2Error):
    """An output would overwrite something the user did not ask to replace."""


class ResourceError(DC2Error):
    """A request would need more memory or disk than allowed."""


class DeviceError(DC2Error):
    """The compute device asked for is not there (``--device cuda`` on a machine without one)."""


class StreamError(DC2Error):
    """A live stream cannot be used: no server, no IMAGE, a malformed or changing IMAGE."""
