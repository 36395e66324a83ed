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
    # --overwrite replaces a DC2 output folder only: this one holds the user's file and no report.json
    with pytest.raises(OutputExistsError, match="not a DC2 output folder"):
        OutputDir(tmp_path / "out", overwrite=True)
    assert (tmp_path / "out" / "mine.txt").read_text() == "user data"
    (tmp_path / "out" / "report.json").write_text("{}")  # an earlier run's output
    with OutputDir(tmp_path / "out", overwrite=True) as stage:
        (stage / "new.txt").write_text("y")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["new.txt"]
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputExistsError, match="not a folder"):
        OutputDir(tmp_path / "afile", overwrite=True)


def test_out_dot_is_the_current_folder_by_name(tmp_path, monkeypatch):
    """`--out .` used to strand the finished output in a hidden ..partial-* folder of the parent."""
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    with OutputDir(".") as stage:
        (stage / "report.json").write_text("{}")
    assert (here / "report.json").is_file() and not list(tmp_path.glob(".*partial*"))
    monkeypatch.chdir(here)  # the folder was replaced: its new self
    with OutputDir(".", overwrite=True) as stage:  # a DC2 output: replaced
        (stage / "report.json").write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here"]
    with pytest.raises(OutputExistsError, match="root"):
        OutputDir("/", overwrite=True)


def test_a_folder_that_appears_while_writing_is_not_replaced(tmp_path):
    """Another run (or a colleague) makes the output folder while this one writes: without overwrite
    it is left as it is and nothing is written; with overwrite only a DC2 output would be replaced."""
    out = tmp_path / "out"
    with pytest.raises(OutputExistsError, match="appeared while the outputs were being written"):
        with OutputDir(out) as stage:
            (stage / "report.json").write_text("{}")
            out.mkdir()
            (out / "precious_notes.txt").write_text("mine")
    assert sorted(p.name for p in out.iterdir()) == ["precious_notes.txt"] and not list(tmp_path.glob(".out.*"))
    (out / "precious_notes.txt").unlink()
    with pytest.raises(OutputExistsError, match="appeared"):
        with OutputDir(out, overwrite=True) as stage:  # empty at the start: replaceable then
            (stage / "report.json").write_text("{}")
            (out / "precious_notes.txt").write_text("mine")
    assert (out / "precious_notes.txt").read_text() == "mine"


def test_an_output_below_a_file_is_refused_before_any_work(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(OutputExistsError, match="is a file, not a folder"):
        OutputDir(tmp_path / "a_file" / "sub" / "out")
