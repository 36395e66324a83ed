"""Fixtures of the SlicerDC2 tests; helpers live in slicer_testlib.py."""
import pytest

from slicer_testlib import tracked_sweep  # noqa: F401  (also makes SlicerDC2/ importable)


@pytest.fixture
def tracked_sweep_file(tmp_path):
    """``tracked.igs.mha`` + ``tracked_mask.igs.mha`` written by dc2core's own PLUS writer."""
    from dc2core.io import write_plus_metafile

    path = tmp_path / "input" / "tracked.igs.mha"
    path.parent.mkdir()
    write_plus_metafile(tracked_sweep(), path, write_masks=True)
    return path
