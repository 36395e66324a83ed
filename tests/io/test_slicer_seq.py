"""Slicer .seq.nrrd image sequences (list-last and list-first layouts) + transform sequences."""
from __future__ import annotations

import numpy as np
import pytest

from dc2core.errors import SweepError
from dc2core.io import read_sweep
from mhafactory import frames_uint8, make_mha, make_nrrd, mat_str, rigid

T, H, W = 4, 6, 5
FR = frames_uint8(T, H, W)  # (T, H, W)


def _list_last(path, **kw):
    data_f = np.transpose(FR, (2, 1, 0))[:, :, None, :]  # (W, H, 1, T), NRRD axis order
    return make_nrrd(path, data_f, kinds="domain domain domain list",
                     directions="(0.3,0,0) (0,0.2,0) (0,0,1) none", **kw)


def _transforms(path, mats, status=None):
    """Header-only metafile as Slicer's Sequences module writes it (no space after '=', no final newline)."""
    lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
             "CompressedData = False", f"DimSize = 0 0 {len(mats)}", "ElementSpacing = 1 1 1",
             "ElementType = MET_UCHAR", "Kinds = domain domain list"]
    for k, m in enumerate(mats):
        lines.append(f"Seq_Frame{k:04d}_ImageToReferenceTransform =" + mat_str(m))
        lines.append(f"Seq_Frame{k:04d}_ImageToReferenceTransformStatus = {(status or {}).get(k, 'OK')}")
        lines.append(f"Seq_Frame{k:04d}_Timestamp = {0.1 * k}")
    lines.append("ElementDataFile = LOCAL")
    path.write_text("\n".join(lines))
    return path


def test_list_last_layout_frames_spacing_timestamps(tmp_path):
    p = _list_last(tmp_path / "cine.seq.nrrd", extra="axis 3 index values:=0 0.5 1 1.5\n")
    s = read_sweep(p)
    assert np.array_equal(s.frames, FR)
    assert s.spacing == pytest.approx((0.3, 0.2))
    np.testing.assert_allclose(s.timestamps, [0, 0.5, 1, 1.5])
    assert s.poses is None and s.name == "cine" and s.meta["format"] == "slicer-seq-nrrd"


@pytest.mark.parametrize("dims4", [True, False])
def test_list_first_layout(tmp_path, dims4):
    data_f = np.transpose(FR, (0, 2, 1))  # (T, W, H)
    if dims4:
        data_f = data_f[..., None]
        kinds, dirs = "list domain domain domain", "none (0.3,0,0) (0,0.2,0) (0,0,1)"
    else:
        kinds, dirs = "list domain domain", "none (0.3,0,0) (0,0.2,0)"
    s = read_sweep(make_nrrd(tmp_path / "old.seq.nrrd", data_f, kinds=kinds, directions=dirs))
    assert np.array_equal(s.frames, FR)
    assert s.spacing == pytest.approx((0.3, 0.2))


def test_companion_transforms_sibling_and_keyword(tmp_path):
    poses = np.stack([rigid(k) for k in range(T)])
    p = _list_last(tmp_path / "cine.seq.nrrd", space="left-posterior-superior")
    _transforms(tmp_path / "cine_transforms.seq.mha", poses)
    s = read_sweep(p)
    # pixel_to_lps = diag(0.3, 0.2, 1) and T_i is RAS-to-RAS: frame_to_world = F T_i F
    f = np.diag([-1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(s.poses, f @ poses @ f, atol=1e-9)
    assert s.spacing == pytest.approx((0.3, 0.2)) and s.meta["world"] == "LPS"
    np.testing.assert_allclose(s.timestamps, 0.1 * np.arange(T))
    other = _transforms(tmp_path / "other.seq.mha", poses[::-1])
    np.testing.assert_allclose(read_sweep(p, transforms=other).poses, f @ poses[::-1] @ f, atol=1e-9)


def test_ras_space_goes_to_lps_with_origin(tmp_path):
    p = _list_last(tmp_path / "r.seq.nrrd", space="right-anterior-superior", origin="(10,20,30)")
    _transforms(tmp_path / "r_transforms.seq.mha", [np.eye(4)] * T)
    s = read_sweep(p)
    expect = np.diag([-1.0, -1.0, 1.0, 1.0])
    expect[:3, 3] = [-10, -20, 30]
    np.testing.assert_allclose(s.poses[0], expect, atol=1e-12)


def test_invalid_transforms_dropped_and_count_mismatch(tmp_path):
    poses = np.stack([rigid(k) for k in range(T)])
    p = _list_last(tmp_path / "c.seq.nrrd")
    _transforms(tmp_path / "c_transforms.seq.mha", poses, status={2: "INVALID"})
    s = read_sweep(p)
    assert s.n_frames == 3 and s.meta["dropped_frames"] == [2]
    assert np.array_equal(s.frames, FR[[0, 1, 3]])
    assert s.meta["tracking_invalid_frames"] == [2] and "left out, images too" in s.meta["read_warnings"][-1]
    k = read_sweep(p, invalid_tracking="keep")  # sensorless work: every image, untracked, the tracked ones listed
    assert k.poses is None and np.array_equal(k.frames, FR) and k.meta["tracked_frames"] == [0, 1, 3]
    assert k.spacing == s.spacing and "no valid tracking" in k.meta["read_warnings"][-1]
    _transforms(tmp_path / "c_transforms.seq.mha", poses[:3])
    with pytest.raises(SweepError, match="3 frames, the image sequence has 4"):
        read_sweep(p)


def test_a_plain_3d_nrrd_reads_its_slices_as_frames_like_a_metafile(tmp_path):
    """A 3-D image written by SimpleITK (``kinds: domain domain domain``, no list axis) is read as
    the metafile reader reads the same image as .mha: the slices are the frames, the first two
    spacings the pixel size. Another 3-D layout without a list axis is still refused."""
    import SimpleITK as sitk

    from dc2core.errors import FileFormatError

    frames = frames_uint8(5, 120, 160)  # 30 mm deep at 0.25 mm: a plausible B-mode frame
    img = sitk.GetImageFromArray(frames)
    img.SetSpacing((0.3, 0.25, 2.0))
    sitk.WriteImage(img, str(tmp_path / "stack.nrrd"))
    sitk.WriteImage(img, str(tmp_path / "stack.mha"))
    assert "kinds: domain domain domain" in (tmp_path / "stack.nrrd").read_bytes()[:400].decode("latin-1")
    a, b = read_sweep(tmp_path / "stack.nrrd", masks=None), read_sweep(tmp_path / "stack.mha", masks=None)
    np.testing.assert_array_equal(a.frames, frames)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_allclose(a.spacing, (0.3, 0.25))
    np.testing.assert_allclose(a.spacing, b.spacing)
    assert a.poses is None
    img.SetSpacing((1.0, 1.0, 1.0))  # SimpleITK's default: no spacing was given
    sitk.WriteImage(img, str(tmp_path / "nospacing.nrrd"))
    with pytest.raises(FileFormatError, match="looks like a placeholder") as e:
        read_sweep(tmp_path / "nospacing.nrrd", masks=None)
    assert "nospacing.nrrd" in str(e.value) and "--pixel-spacing" in str(e.value)
    given = read_sweep(tmp_path / "nospacing.nrrd", masks=None, spacing=(0.3, 0.25))  # what the message says
    np.testing.assert_allclose(given.spacing, (0.3, 0.25))
    np.testing.assert_array_equal(given.frames, frames)
    bad = make_nrrd(tmp_path / "v.nrrd", np.zeros((5, 6, 3), np.uint8), kinds="domain vector domain",
                    directions="(0.3,0,0) none (0,0.2,0)")
    with pytest.raises(FileFormatError, match="exactly one axis 'list'"):
        read_sweep(bad, masks=None)
