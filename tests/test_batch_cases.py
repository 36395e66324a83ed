import numpy as np
import pytest

from dc2core import geometry as g
from dc2core.batch import list_cases
from dc2core.errors import DC2Error
from dc2core.reconstruct import sweep_length_mm, write_trajectory_csv


def test_list_cases_folder_skips_masks_and_raw(tmp_path):
    for name in ["b.igs.mha", "a.igs.mha", "a_mask.igs.mha", "c.raw", "notes.txt", "d.seq.nrrd"]:
        (tmp_path / name).write_bytes(b"x")
    cases = list_cases(tmp_path)
    assert [c["case"] for c in cases] == ["a", "b", "d"]


def test_list_cases_manifest_relative_paths(tmp_path):
    (tmp_path / "m.csv").write_text("case,path,mask_path\nx,sub/x.igs.mha,sub/x_mask.igs.mha\ny,/abs/y.h5,\n")
    cases = list_cases(tmp_path / "m.csv")
    assert cases[0]["input"] == str(tmp_path / "sub/x.igs.mha")
    assert cases[0]["masks"] == str(tmp_path / "sub/x_mask.igs.mha")
    assert cases[1]["masks"] is None


@pytest.mark.parametrize("content, msg", [
    ("case,file\nx,a.mha\n", "'path' column"),
    ("case,path\nx,a.mha\nx,b.mha\n", "not unique"),
])
def test_list_cases_bad_manifest(tmp_path, content, msg):
    (tmp_path / "m.csv").write_text(content)
    with pytest.raises(DC2Error, match=msg):
        list_cases(tmp_path / "m.csv")


def test_list_cases_empty_or_missing(tmp_path):
    with pytest.raises(DC2Error, match="no sweep files"):
        list_cases(tmp_path)
    with pytest.raises(DC2Error, match="no such"):
        list_cases(tmp_path / "nope")


def test_trajectory_csv_round_trip(tmp_path):
    poses = g.integrate(np.random.default_rng(0).normal(scale=0.5, size=(9, 6)))
    write_trajectory_csv(poses, tmp_path / "t.csv")
    data = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert data.shape == (10, 17)
    np.testing.assert_array_equal(data[:, 0], np.arange(10))
    np.testing.assert_allclose(data[:, 1:].reshape(10, 4, 4), poses, atol=1e-7)


def test_sweep_length_known_answer():
    poses = g.integrate(np.tile([0, 0, 0.5, 0, 0, 0], (20, 1)))
    assert sweep_length_mm(poses, [3.0, 4.0, 0.0]) == pytest.approx(10.0)
