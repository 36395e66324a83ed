import os
import stat

import pytest

from dc2core.errors import OutputExistsError
from dc2core.io.outputs import OutputDir, atomic_file


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_outputs_get_the_umask_mode_and_nothing_is_half_written(tmp_path):
    mask = os.umask(0o022)
    try:
        with OutputDir(tmp_path / "out") as stage:
            (stage / "a.txt").write_text("x")
        assert _mode(tmp_path / "out") == 0o755
        with atomic_file(tmp_path / "f.bin") as tmp:
            tmp.write_bytes(b"1")
        assert _mode(tmp_path / "f.bin") == 0o644
    finally:
        os.umask(mask)
    with pytest.raises(RuntimeError):
        with OutputDir(tmp_path / "broken") as stage:
            (stage / "half.txt").write_text("x")
            raise RuntimeError("crash mid-write")
    assert not (tmp_path / "broken").exists() and not list(tmp_path.glob(".broken.partial-*"))


def test_existing_outputs_are_kept_unless_overwrite(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("user data")
    with pytest.raises(OutputExistsError):
        OutputDir(tmp_path / "out")
    with OutputDir(tmp_path / "out", overwrite=True) as stage:
        (stage / "new.txt").write_text("y")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["new.txt"]
