"""SlicerDC2Lib.results: reading dc2's outputs and placing them in Slicer's RAS space."""
import json

import nibabel
import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.geometry import params_to_matrix
from dc2core.report import write_trajectory_csv
from SlicerDC2Lib import results

F = np.diag([-1.0, -1.0, 1.0, 1.0])


def _oblique_image(path, shape=(6, 7, 8), spacing=(0.4, 0.7, 1.1), origin=(10.0, -20.0, 5.5),
                   angles=(25.0, -40.0, 60.0), dtype=np.float32):
    img = sitk.GetImageFromArray(np.zeros(shape, dtype))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(params_to_matrix([0, 0, 0, *angles])[:3, :3].ravel().tolist())
    sitk.WriteImage(img, str(path))
    return img


def test_ijk_to_ras_equals_nibabel_affine(tmp_path):
    """Two independent readers agree: our ITK->RAS rule and nibabel's NIfTI affine."""
    path = tmp_path / "v.nii.gz"
    _oblique_image(path)
    geom = results.read_geometry(path)
    assert geom.size == (8, 7, 6)
    np.testing.assert_allclose(results.ijk_to_ras(geom), nibabel.load(str(path)).affine, atol=1e-5)


def test_ijk_to_ras_known_point(tmp_path):
    img = _oblique_image(tmp_path / "v.mha")
    geom = results.read_geometry(tmp_path / "v.mha")
    p_lps = np.array(img.TransformIndexToPhysicalPoint((3, 4, 5)))
    p_ras = results.ijk_to_ras(geom) @ np.array([3, 4, 5, 1.0])
    np.testing.assert_allclose(p_ras[:3], [-p_lps[0], -p_lps[1], p_lps[2]], atol=1e-9)


def test_same_grid(tmp_path):
    _oblique_image(tmp_path / "a.nii.gz")
    _oblique_image(tmp_path / "b.nii.gz", dtype=np.uint8)
    _oblique_image(tmp_path / "c.nii.gz", origin=(10.0, -20.0, 6.5))
    a, b, c = (results.read_geometry(tmp_path / f"{n}.nii.gz") for n in "abc")
    assert a.same_grid(b) and not a.same_grid(c)


def test_read_geometry_rejects_2d_and_garbage(tmp_path):
    sitk.WriteImage(sitk.Image(4, 5, sitk.sitkUInt8), str(tmp_path / "flat.mha"))
    with pytest.raises(ValueError, match="3D"):
        results.read_geometry(tmp_path / "flat.mha")
    (tmp_path / "junk.nii.gz").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.nii.gz"):
        results.read_geometry(tmp_path / "junk.nii.gz")


def _poses(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return params_to_matrix(np.column_stack([rng.uniform(-30, 30, (n, 3)), rng.uniform(-60, 60, (n, 3))]))


def test_trajectory_csv_round_trip_with_dc2s_writer(tmp_path):
    poses = _poses()
    write_trajectory_csv(poses, tmp_path / "trajectory.csv")
    np.testing.assert_allclose(results.read_trajectory_csv(tmp_path / "trajectory.csv"), poses, atol=1e-6)


def test_trajectory_csv_params_and_3x4_forms(tmp_path):
    poses = _poses(4, seed=1)
    from dc2core.geometry import matrix_to_params

    p = matrix_to_params(poses)
    rows = ["frame,tx,ty,tz,ax,ay,az"] + [",".join([str(i)] + [repr(float(v)) for v in r]) for i, r in enumerate(p)]
    (tmp_path / "p.csv").write_text("\n".join(rows) + "\n")
    np.testing.assert_allclose(results.read_trajectory_csv(tmp_path / "p.csv"), poses, atol=1e-9)
    head = "# comment\n" + ",".join(f"m_{r}_{c}" for r in range(3) for c in range(4))
    body = [",".join(repr(float(v)) for v in m[:3].ravel()) for m in poses]
    (tmp_path / "m.csv").write_text(head + "\n" + "\n".join(body) + "\n")
    np.testing.assert_allclose(results.read_trajectory_csv(tmp_path / "m.csv"), poses, atol=1e-12)


@pytest.mark.parametrize("text, match", [
    ("frame\n", "at least one pose"),
    ("a,b,c\n1,2,3\n", "neither"),
    ("frame,m00\n1\n", "every row"),
    ("tx,ty,tz,ax,ay,az\n1,2,x,4,5,6\n", "non-numeric"),
    ("tx,ty,tz,ax,ay,az\n1,2,nan,4,5,6\n", "NaN"),
])
def test_bad_trajectory_csv(tmp_path, text, match):
    (tmp_path / "t.csv").write_text(text)
    with pytest.raises(ValueError, match=match):
        results.read_trajectory_csv(tmp_path / "t.csv")


def test_poses_lps_to_ras_moves_points_like_the_point_rule():
    poses = _poses(5, seed=2)
    ras = results.poses_lps_to_ras(poses)
    q = np.array([4.0, -2.0, 7.0, 1.0])
    for t in range(5):
        np.testing.assert_allclose(ras[t] @ (F @ q), F @ (poses[t] @ q), atol=1e-12)
    np.testing.assert_allclose(results.poses_lps_to_ras(ras), poses, atol=1e-12)  # its own inverse
    with pytest.raises(ValueError, match="4, 4"):
        results.poses_lps_to_ras(np.eye(3))


def test_replay_transforms():
    poses_ras = results.poses_lps_to_ras(_poses(3, seed=3))
    np.testing.assert_allclose(results.replay_transforms(poses_ras, (0.5, 0.5)), poses_ras)
    sx, sy = 0.3, 0.6
    frame_ijk = np.diag([sx, sy, 1.0, 1.0])
    frame_ijk[:3, 3] = [1.0, 2.0, 3.0]
    moves = results.replay_transforms(poses_ras, (sx, sy), frame_ijk)
    ijk = np.array([5.0, 7.0, 0.0, 1.0])
    for t in range(3):
        np.testing.assert_allclose(moves[t] @ frame_ijk @ ijk, poses_ras[t] @ F @ np.diag([sx, sy, 1, 1]) @ ijk,
                                   atol=1e-9)


def test_collect_outputs(tmp_path):
    with pytest.raises(ValueError, match="no volume.nii.gz"):
        results.collect_outputs(tmp_path)
    _oblique_image(tmp_path / "volume.nrrd")
    (tmp_path / "report.json").write_text(json.dumps({"frames": 3, "files": {"volume": "volume.nrrd"}}))
    out = results.collect_outputs(tmp_path)
    assert out.volume.name == "volume.nrrd" and out.segmentation is None and out.trajectory is None
    assert out.report["frames"] == 3
    (tmp_path / "report.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        results.collect_outputs(tmp_path)


def test_report_text():
    text = results.report_text({"frames": 120, "sweep_length_mm": 41.23456, "timings_s": {"infer": 3.5},
                                "poses": list(range(20))})
    assert text.splitlines() == ["frames: 120", "sweep_length_mm: 41.23", "timings_s:", "  infer: 3.5",
                                 "poses: [20 values]"]


def test_report_text_leads_with_the_trust_verdict():
    text = results.report_text({"frames": 3, "trust": {"verdict": "doubtful", "reasons": ["wide drift band"]},
                                "uncertainty": {"final_drift_mm_p90": 7.25}})
    lines = text.splitlines()
    assert lines[0] == "TRUST: DOUBTFUL" and lines[1] == "  - wide drift band"
    assert "7.2 mm" in lines[2] and "frames: 3" in text
    assert results.report_text({"frames": 3}).splitlines()[0] == "frames: 3"
