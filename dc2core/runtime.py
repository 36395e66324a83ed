"""Process-wide settings that make torch fast on small CPUs (see MACHINE-NOTES).

``OMP_WAIT_POLICY=PASSIVE`` must be in the environment before torch loads: the
package sets it (without overriding a user's value) on import. ``setup_torch``
must run before the first torch op: denormal flushing avoids a 5x slowdown in
training a freshly initialised 3D network.
"""
from __future__ import annotations

import contextlib
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
_done = False


_frozen: set = set()


@contextlib.contextmanager
def caller_torch_threads():
    """Put torch's intra-op thread count back as the caller had it: numba's OpenMP threading layer
    shares the OpenMP runtime with torch, so its first parallel kernel (or a ``numba.set_num_threads``)
    changes ``torch.get_num_threads()`` too, which a pipeline that pins torch per worker would not
    expect. (Only when torch was already imported: otherwise the caller has no setting to keep.)"""
    torch = sys.modules.get("torch")
    n = torch.get_num_threads() if torch is not None else None
    try:
        yield
    finally:
        if n is not None and torch.get_num_threads() != n:
            torch.set_num_threads(n)


def freeze_imports(after: str = "imports") -> None:
    """Move every object that exists now out of the cyclic garbage collector's reach
    (``gc.freeze()``), right after a heavy import (torch, numba: hundreds of thousands of
    import-time objects that live as long as the process anyway). The collections during a run
    then no longer traverse them, nor does the interpreter's shutdown, which otherwise took about
    1 s at the end of a ``dc2 reconstruct`` on the project's 2-vCPU machine. Objects freed by their
    reference count are freed as before.

    Once per process for each ``after`` (the import it follows): a program that reconstructs case
    after case keeps only the cyclic garbage that existed at its first call, instead of all that
    exists at every call (before, that grew without bound: 38 MB a call in a red team's loop)."""
    import gc

    if after in _frozen:
        return
    _frozen.add(after)
    gc.collect(1)  # the young generations' garbage is cheap to free first
    gc.freeze()


def setup_torch(threads: int | None = None):
    """Import torch with the project's CPU settings; return the module (the first call also
    :func:`freeze_imports`)."""
    global _done
    import torch

    if not _done:
        torch.set_flush_denormal(True)
        n = threads or int(os.environ.get("DC2_THREADS", "0")) or (os.cpu_count() or 1)
        torch.set_num_threads(max(1, n))
        freeze_imports("torch")
        _done = True
    return torch


def resolve_device(name: str | None):
    """'cpu', 'cuda', 'cuda:1' or None (cuda if available) -> torch.device, with a clear error."""
    torch = setup_torch()
    from .errors import DeviceError

    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"--device {name} was asked for, but torch sees no CUDA device on this machine")
    return dev
