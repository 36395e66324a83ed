"""NIfTI frame stacks (``.nii`` / ``.nii.gz``), written by SimpleITK as a Python pipeline would:
read as the same image is read as ``.mha``; placeholder spacing, 4-D, colour and corrupt files."""
import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep, require_metric_spacing
from dc2core.io.read import sweep_suffixes

from mhafactory import frames_uint8


def _write(frames, spacing, path):
    img = sitk.GetImageFromArray(frames)
    img.SetSpacing(spacing)
    sitk.WriteImage(img, str(path))
    return path


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii"])
def test_frames_and_spacing_as_the_same_image_as_mha(tmp_path, suffix):
    frames = frames_uint8(6, 120, 160)
    a = read_sweep(_write(frames, (0.3, 0.25, 1.5), tmp_path / f"case7{suffix}"), masks=None)
    b = read_sweep(_write(frames, (0.3, 0.25, 1.5), tmp_path / "case7.mha"), masks=None)
    np.testing.assert_array_equal(a.frames, frames)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_allclose(a.spacing, b.spacing, rtol=1e-6)
    assert a.poses is None and a.name == "case7" and a.meta["format"] == "nifti"
    assert not a.meta["spacing_placeholder"]
    assert require_metric_spacing(a) is a
    assert suffix in sweep_suffixes()


def test_a_4d_stack_with_one_slice_per_time_point(tmp_path):
    frames = frames_uint8(4, 100, 80).astype(np.float32)
    img = sitk.JoinSeries([sitk.GetImageFromArray(f[None]) for f in frames])  # (x, y, 1, t)
    img.SetSpacing((0.4, 0.4, 1.0, 1.0))
    sitk.WriteImage(img, str(tmp_path / "s.nii.gz"))
    s = read_sweep(tmp_path / "s.nii.gz", masks=None)
    assert s.frames.shape == (4, 100, 80) and s.frames.dtype == np.float32
    np.testing.assert_allclose(s.frames, frames)
    np.testing.assert_allclose(s.spacing, (0.4, 0.4))


def test_writer_default_spacing_is_a_placeholder_until_a_spacing_is_given(tmp_path):
    p = _write(frames_uint8(3, 240, 320), (1.0, 1.0, 1.0), tmp_path / "nospacing.nii.gz")
    s = read_sweep(p, masks=None)
    assert s.meta["spacing_placeholder"]
    with pytest.raises(SweepError, match="placeholder") as e:
        require_metric_spacing(s)
    assert "nospacing.nii.gz" in str(e.value) and "--pixel-spacing" in str(e.value)
    given = read_sweep(p, masks=None, spacing=(0.2, 0.2))
    assert given.spacing == (0.2, 0.2) and not given.meta["spacing_placeholder"]
    assert require_metric_spacing(given) is given


def test_colour_and_corrupt_files_name_the_file(tmp_path):
    rgb = sitk.GetImageFromArray(np.zeros((3, 50, 60, 3), np.uint8), isVector=True)
    sitk.WriteImage(rgb, str(tmp_path / "rgb.nii.gz"))
    with pytest.raises(FileFormatError, match="3 components") as e:
        read_sweep(tmp_path / "rgb.nii.gz", masks=None)
    assert "rgb.nii.gz" in str(e.value)
    (tmp_path / "bad.nii.gz").write_bytes(b"\x1f\x8b not a nifti at all")
    with pytest.raises(FileFormatError, match="cannot read NIfTI") as e:
        read_sweep(tmp_path / "bad.nii.gz", masks=None)
    assert "bad.nii.gz" in str(e.value)


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_a_cut_file_or_a_header_declaring_more_than_its_file_holds_is_refused(tmp_path, suffix):
    """An interrupted copy: ITK fills the missing frames with zeros and says nothing; DC2 refuses it,
    as it refuses a cut .mha, before allocating what the header declares."""
    import gzip

    whole = _write(frames_uint8(8, 120, 64), (0.2, 0.1, 1.0), tmp_path / "whole.nii")
    data = whole.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) // 2] if suffix == ".nii" else gzip.compress(data)[: len(gzip.compress(data)) // 2])
    with pytest.raises(FileFormatError, match="truncated|cut short") as e:
        read_sweep(cut, masks=None)
    assert f"cut{suffix}" in str(e.value)
    # a 1 kB file whose header declares 30,000 frames of 480 x 640
    head = bytearray(data[:352])
    head[40:56] = np.array([3, 640, 480, 30000, 1, 1, 1, 1], "<i2").tobytes()
    bomb = tmp_path / f"bomb{suffix}"
    bomb.write_bytes(bytes(head) + b"\0" * 648 if suffix == ".nii" else gzip.compress(bytes(head) + b"\0" * 648))
    with pytest.raises(FileFormatError, match="NIfTI header declares 9216000000 bytes"):
        read_sweep(bomb, masks=None)
