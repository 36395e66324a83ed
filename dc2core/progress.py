"""One progress reporter for every command.

- ``fmt="auto"``: a tqdm bar when stderr is a terminal, silent otherwise.
- ``fmt="jsonl"``: one JSON object per line on stderr, for programs that drive
  ``dc2`` as a subprocess (the Slicer module)::

      {"event": "progress", "stage": "infer", "done": 12, "total": 40}
      {"event": "stage", "stage": "compound"}

- ``fmt="none"``: silent.
"""
from __future__ import annotations

import json
import sys
import time

FORMATS = ("auto", "jsonl", "none")


class Progress:
    def __init__(self, fmt: str = "auto", stream=None):
        if fmt not in FORMATS:
            raise ValueError(f"progress format must be one of {FORMATS}, got {fmt!r}")
        self.stream = stream or sys.stderr
        if fmt == "auto":
            fmt = "tty" if getattr(self.stream, "isatty", lambda: False)() else "none"
        self.fmt = fmt
        self._bar = None
        self._last = 0.0

    def _emit(self, obj):
        self.stream.write(json.dumps(obj) + "\n")
        self.stream.flush()

    def stage(self, name: str, total: int | None = None):
        """Start a named stage (closing the previous bar)."""
        self.close()
        self._stage = name
        if self.fmt == "jsonl":
            self._emit({"event": "stage", "stage": name, "total": total})
        elif self.fmt == "tty" and total:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=name, file=self.stream, leave=False, dynamic_ncols=True)
        return self

    def update(self, done: int, total: int, **extra):
        """Report absolute progress of the current stage (rate-limited to 10 Hz for jsonl)."""
        if self.fmt == "jsonl":
            now = time.monotonic()
            if done >= total or now - self._last > 0.1:
                self._last = now
                self._emit({"event": "progress", "stage": getattr(self, "_stage", ""), "done": done, "total": total, **extra})
        elif self._bar is not None:
            self._bar.n = done
            if extra:
                self._bar.set_postfix(extra, refresh=False)
            self._bar.refresh()

    def message(self, text: str):
        """A warning or note the user should see (always shown, except fmt='none' prints plain)."""
        if self.fmt == "jsonl":
            self._emit({"event": "message", "text": text})
        else:
            self.stream.write(f"dc2: {text}\n")

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def add_progress_argument(parser):
    parser.add_argument("--progress-format", choices=FORMATS, default="auto",
                        help="progress on stderr: tqdm on a terminal (auto), JSON lines, or none")
