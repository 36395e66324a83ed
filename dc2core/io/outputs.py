"""Writing outputs without losing or half-writing anything.

- :class:`OutputDir` stages a whole output folder under a temporary sibling name and
  renames it into place only when everything was written; on any error the staging
  folder is removed and an existing folder is untouched.
- :func:`atomic_file` does the same for a single file (write a temp file in the same
  folder, then ``os.replace``).
- Neither replaces what exists unless ``overwrite=True``; and even then :class:`OutputDir`
  replaces only a folder that is empty or that DC2 wrote (it holds a ``report.json`` or an
  evaluation's ``summary.json``), so that ``--out`` pointed at a folder of recordings, a project
  folder or the current one does not delete what the user keeps there.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import OutputExistsError


def umask_mode(path: str | Path) -> None:
    """Give a file or folder the mode a plain ``open``/``mkdir`` would (0666/0777 less the umask).

    ``tempfile.mkstemp``/``mkdtemp`` create 0600/0700 entries; outputs that are renamed into
    place must not end up unreadable to the user's colleagues or pipelines.
    """
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, (0o777 if Path(path).is_dir() else 0o666) & ~mask)


def check_new_path(path: str | Path, *, overwrite: bool) -> Path:
    """Refuse an existing, non-empty output unless ``overwrite``."""
    p = Path(path)
    if p.exists() and not overwrite:
        if p.is_dir() and not any(p.iterdir()):
            return p
        raise OutputExistsError("exists already; pass --overwrite to replace it", path=p)
    return p


#: Files whose presence marks a folder as a DC2 output, which ``--overwrite`` may replace.
OUTPUT_MARKERS = ("report.json", "summary.json")


def check_replaceable(path: Path, *, markers=OUTPUT_MARKERS) -> None:
    """Refuse to replace ``path`` (``--overwrite``) unless it is an empty folder or a DC2 output
    folder (one of ``markers`` in it): a file, or a folder of anything else, is the user's.

    Raises:
        OutputExistsError: naming the folder and why.
    """
    if not path.exists():
        return
    if not path.is_dir():
        raise OutputExistsError("exists and is not a folder: not replaced, even with --overwrite; choose another "
                                "--out", path=path)
    if any(path.iterdir()) and not any((path / m).is_file() for m in markers):
        raise OutputExistsError(f"exists and is not a DC2 output folder (no {' or '.join(markers)} in it): not "
                                "replaced, even with --overwrite, so that nothing kept there is deleted; choose a "
                                "new or empty --out", path=path)


def check_output_dir(path: str | Path, *, overwrite: bool) -> Path:
    """What :class:`OutputDir` will refuse, checked before any work: an existing output without
    ``overwrite``, with it a folder DC2 did not write, the root. Returns the resolved path."""
    p = Path(path).expanduser().resolve()
    if p.parent == p:
        raise OutputExistsError("is the file system's root: choose an output folder", path=p)
    up = p.parent
    while not up.exists() and up.parent != up:
        up = up.parent
    if not up.is_dir():
        raise OutputExistsError(f"cannot be made: {up} is a file, not a folder", path=p)
    check_new_path(p, overwrite=overwrite)
    if overwrite:
        check_replaceable(p)
    return p


class OutputDir:
    """Context manager: ``with OutputDir(out, overwrite=False) as stage: write into stage``.

    The path is resolved first (``--out .`` is the current folder, by its name). With
    ``overwrite`` only an empty folder or a DC2 output folder is replaced
    (:func:`check_replaceable`)."""

    def __init__(self, path: str | Path, *, overwrite: bool = False):
        self.path = check_output_dir(path, overwrite=overwrite)
        self.overwrite = overwrite
        self.stage: Path | None = None

    def __enter__(self) -> Path:
        parent = self.path.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        self.stage = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=parent))
        umask_mode(self.stage)
        return self.stage

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            shutil.rmtree(self.stage, ignore_errors=True)
            return False
        try:  # what check_output_dir allowed may have changed while the outputs were written
            if self.overwrite:
                check_replaceable(self.path)
            else:
                check_new_path(self.path, overwrite=False)
        except OutputExistsError:
            shutil.rmtree(self.stage, ignore_errors=True)
            raise OutputExistsError("appeared while the outputs were being written (another run writing the same "
                                    "folder?): it is left as it is and nothing was written; run again with another "
                                    "output folder" + ("" if self.overwrite else ", or --overwrite if it is a DC2 "
                                                       "output to replace"), path=self.path) from None
        old = None
        if self.path.exists():
            old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
            os.replace(self.path, old)
        os.replace(self.stage, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()
        return False


@contextlib.contextmanager
def atomic_file(path: str | Path, *, overwrite: bool = False, suffix: str | None = None):
    """Yield a temporary path in the target's folder; rename it to ``path`` on success.

    ``suffix`` keeps an extension a writer needs to pick its format (e.g. ``.igs.mha``).
    """
    p = check_new_path(path, overwrite=overwrite)
    p.absolute().parent.mkdir(parents=True, exist_ok=True)
    sfx = suffix if suffix is not None else "".join(p.suffixes)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.partial-", suffix=sfx, dir=p.absolute().parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        umask_mode(tmp)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
