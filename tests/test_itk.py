"""ITK export: exact geometry through SimpleITK, and an independent reader (nibabel, RAS)."""
from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.compounding import CompoundConfig, Grid, compound, compound_masks
from dc2core.errors import FileFormatError, GeometryError, OutputExistsError
from dc2core.geometry import params_to_matrix
from dc2core.io.itk import read_image, write_image

from test_compounding import CENTRE, sphere_sweep


def oblique_grid():
    rot = params_to_matrix([0, 0, 0, 20.0, -40.0, 75.0])[:3, :3]
    return Grid(origin=np.array([-12.5, 33.25, 7.125]), spacing=np.array([0.3, 0.45, 0.7]), direction=rot, size=(7, 5, 4))


@pytest.mark.parametrize("ext", [".nii.gz", ".nii", ".nrrd", ".mha"])
def test_round_trip_exact_geometry(tmp_path, ext):
    g = oblique_grid()
    a = np.arange(np.prod(g.shape), dtype=np.float32).reshape(g.shape)
    p = write_image(a, g, tmp_path / f"v{ext}")
    b, g2 = read_image(p)
    assert np.array_equal(a, b) and g2.size == g.size
    tol = 1e-4 if ext.startswith(".nii") else 1e-12  # NIfTI stores a float32 affine
    assert np.allclose(g2.origin, g.origin, atol=tol) and np.allclose(g2.spacing, g.spacing, atol=tol)
    assert np.allclose(g2.direction, g.direction, atol=tol)
    # a voxel's physical point is the grid's world point
    img = sitk.ReadImage(str(p))
    assert np.allclose(img.TransformIndexToPhysicalPoint((6, 4, 3)), g.to_world([6, 4, 3]), atol=tol * 100)
    assert not list(tmp_path.glob(".*partial*"))


def test_uint8_labelmap_and_refusals(tmp_path):
    g = oblique_grid()
    lab = np.zeros(g.shape, np.uint8)
    lab[1, 2, 3] = 1
    p = write_image(lab, g, tmp_path / "s.nii.gz")
    b, _ = read_image(p)
    assert b.dtype == np.uint8 and np.array_equal(b, lab)
    with pytest.raises(OutputExistsError):
        write_image(lab, g, p)
    write_image(lab * 0, g, p, overwrite=True)
    assert read_image(p)[0].sum() == 0
    with pytest.raises(GeometryError):
        write_image(lab[:-1], g, tmp_path / "bad.nii.gz")
    with pytest.raises(FileFormatError):
        write_image(lab, g, tmp_path / "bad.png")
    with pytest.raises(FileFormatError):
        read_image(tmp_path / "missing.nii.gz")
    (tmp_path / "junk.nrrd").write_bytes(b"not an image")
    with pytest.raises(FileFormatError):
        read_image(tmp_path / "junk.nrrd")


@pytest.mark.parametrize("ext", [".nii.gz", ".nrrd", ".mha"])
def test_sphere_centre_in_physical_space(tmp_path, ext):
    """Oblique sphere sweep, non-square pixels -> the written file puts the sphere at its world centre."""
    sweep, poses = sphere_sweep()
    vol = compound(sweep, config=CompoundConfig(spacing_mm=0.4, interpolation="linear"))
    lab = compound_masks(sweep.masks, poses, vol.grid, sweep.spacing)
    p = write_image(vol.image, vol.grid, tmp_path / f"volume{ext}")
    q = write_image(lab, vol.grid, tmp_path / f"seg{ext}")
    for path, thr in ((p, 125), (q, 0.5)):
        img = sitk.ReadImage(str(path))
        arr = sitk.GetArrayFromImage(img)
        k, j, i = np.nonzero(arr > thr)
        pts = np.array([img.TransformContinuousIndexToPhysicalPoint(c) for c in
                        np.stack([i, j, k], 1).astype(float)[:: max(1, len(i) // 3000)]])
        ci = np.stack([i, j, k], 1).mean(0)
        centre = np.array(img.TransformContinuousIndexToPhysicalPoint(tuple(ci)))
        assert np.linalg.norm(centre - CENTRE) < 0.4, (path, centre)
        assert np.linalg.norm(pts.mean(0) - CENTRE) < 0.6


def test_nibabel_finds_the_sphere_at_ras(tmp_path):
    sweep, poses = sphere_sweep()
    vol = compound(sweep, config=CompoundConfig(spacing_mm=0.4))
    p = write_image(vol.image, vol.grid, tmp_path / "volume.nii.gz")
    img = nib.load(str(p))
    data = np.asarray(img.dataobj)  # nibabel: (i, j, k) order
    i, j, k = np.nonzero(data > 125)
    ras = nib.affines.apply_affine(img.affine, np.stack([i, j, k], 1).mean(0))
    assert np.linalg.norm(ras - CENTRE * np.array([-1, -1, 1])) < 0.4
    expect = np.diag([-1.0, -1.0, 1.0, 1.0]) @ vol.grid.index_to_world
    assert np.allclose(img.affine, expect, atol=1e-4)
    assert int(img.header["qform_code"]) > 0 and int(img.header["sform_code"]) > 0


@pytest.mark.parametrize("isal,header", [(True, True), (False, True), (False, False)])
def test_nii_gz_holds_exactly_simpleitks_nifti(tmp_path, monkeypatch, isal, header):
    """Our level-1 gzip decompresses to the very bytes SimpleITK's own .nii.gz holds (header and
    data), with ISA-L or with zlib, from SimpleITK's header of one slice plus the array's bytes or
    (where that header is refused) from SimpleITK's whole .nii."""
    import gzip
    import sys

    from dc2core.io import itk

    if isal:
        pytest.importorskip("isal")
    else:
        monkeypatch.setitem(sys.modules, "isal", None)  # as if it were not installed: zlib
    if not header:
        monkeypatch.setattr(itk, "_nifti_header", lambda a, image, scratch: None)
    g = oblique_grid()
    rng = np.random.default_rng(3)
    arrays = (rng.random(g.shape).astype(np.float32) * (rng.random(g.shape) < 0.5),
              (rng.random(g.shape) < 0.3).astype(np.uint8))
    for k, a in enumerate(arrays):
        p = write_image(a, g, tmp_path / f"ours{k}.nii.gz")
        img = sitk.GetImageFromArray(a)
        img.SetOrigin(tuple(g.origin)), img.SetSpacing(tuple(g.spacing)), img.SetDirection(tuple(g.direction.ravel()))
        ref = tmp_path / f"itk{k}.nii.gz"
        sitk.WriteImage(img, str(ref), useCompression=True)
        assert gzip.decompress(p.read_bytes()) == gzip.decompress(ref.read_bytes())
        assert np.array_equal(read_image(p)[0], a)
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted(  # no scratch .nii left behind
        f"{w}{k}.nii.gz" for w in ("ours", "itk") for k in range(len(arrays)))


def test_gzip_file_round_trip(tmp_path):
    import gzip

    from dc2core.io.itk import gzip_file

    data = np.random.default_rng(0).integers(0, 4, 5_000_000, dtype=np.uint8).tobytes()
    src = tmp_path / "a.bin"
    src.write_bytes(data * 8)  # 40 MB: three pieces, three gzip members
    for threads in (1, 2, 3):
        gzip_file(src, tmp_path / f"a{threads}.bin.gz", threads=threads)
        assert gzip.decompress((tmp_path / f"a{threads}.bin.gz").read_bytes()) == data * 8


def test_a_volume_of_several_gzip_members_reads_back(tmp_path):
    """Above 16 MiB the .nii.gz holds several gzip members (compressed in parallel): SimpleITK
    (ITK's zlib reader, as Slicer uses) and nibabel read the whole volume."""
    import gzip

    rot = params_to_matrix([0, 0, 0, 10.0, 20.0, -30.0])[:3, :3]
    g = Grid(origin=np.array([4.0, -2.0, 9.5]), spacing=np.array([0.2, 0.25, 0.3]), direction=rot, size=(256, 240, 80))
    a = np.random.default_rng(5).random(g.shape, dtype=np.float32)  # 19.7 MB: two members
    p = write_image(a, g, tmp_path / "big.nii.gz")
    data = p.read_bytes()
    assert data.count(b"\x1f\x8b\x08") >= 2 and len(gzip.decompress(data)) == 352 + a.nbytes
    b, g2 = read_image(p)
    assert np.array_equal(a, b) and g2.size == g.size and np.allclose(g2.direction, g.direction, atol=1e-5)
    assert np.array_equal(np.asarray(nib.load(str(p)).dataobj).transpose(2, 1, 0), a)


def test_slicer_segmentation_fields_give_the_labelmaps_extent():
    """Slicer's segmentation header: the extent of label 1 as i0 i1 j0 j1 k0 k1; an empty labelmap
    gets Slicer's empty extent."""
    import numpy as np

    from dc2core.io.itk import slicer_segmentation_fields

    a = np.zeros((5, 6, 7), np.uint8)
    a[1:3, 2, 3:6] = 1
    f = slicer_segmentation_fields(a)
    assert f["Segment0_Extent"] == "3 5 2 2 1 2" and f["Segment0_Name"] == "prostate"
    assert slicer_segmentation_fields(np.zeros((2, 2, 2), np.uint8))["Segment0_Extent"] == "0 -1 0 -1 0 -1"
