"""dc2core.surface: the segmentation's closed surface in world mm (LPS), as written beside it."""
import numpy as np
import pytest
import vtk
from vtk.util.numpy_support import vtk_to_numpy

from dc2core.compounding import Grid
from dc2core.errors import DC2Error
from dc2core.geometry import params_to_matrix
from dc2core.surface import HEADER, segmentation_surface, surface_summary, write_surface


def _oblique_grid(size=(90, 80, 70), spacing=(0.5, 0.6, 0.8)):
    return Grid(origin=np.array([10.0, -20.0, 30.0]), spacing=np.array(spacing, float),
                direction=params_to_matrix([0, 0, 0, 20.0, -35.0, 50.0])[:3, :3], size=size)


def _ball(grid, centre_ijk, radius_mm):
    """(nz, ny, nx) mask of a ball around voxel ``centre_ijk`` and its world centre."""
    k, j, i = np.mgrid[0:grid.size[2], 0:grid.size[1], 0:grid.size[0]]
    local = np.stack([i, j, k], -1) * grid.spacing
    c = np.asarray(centre_ijk, float) * grid.spacing
    return (np.linalg.norm(local - c, axis=-1) <= radius_mm).astype(np.uint8), grid.to_world(np.asarray(centre_ijk, float))


def _open_edges(poly) -> int:
    fe = vtk.vtkFeatureEdges()
    fe.SetInputData(poly)
    fe.BoundaryEdgesOn()
    fe.NonManifoldEdgesOn()
    fe.FeatureEdgesOff()
    fe.ManifoldEdgesOff()
    fe.Update()
    return fe.GetOutput().GetNumberOfCells()


def test_a_ball_on_an_oblique_anisotropic_grid_is_a_closed_sphere_where_the_image_puts_it(tmp_path):
    grid = _oblique_grid()
    mask, centre = _ball(grid, (40, 35, 30), 15.0)
    poly = segmentation_surface(mask, grid)
    pts = vtk_to_numpy(poly.GetPoints().GetData()).astype(float)
    r = np.linalg.norm(pts - centre, axis=1)
    assert abs(r.mean() - 15.0) < 0.1 and r.min() > 14.5 and r.max() < 15.5  # in the world, not in index space
    normals = vtk_to_numpy(poly.GetPointData().GetNormals())
    assert np.all(np.sum(normals * (pts - centre), axis=1) > 0)  # pointing out, rotated with the points
    assert _open_edges(poly) == 0
    s = surface_summary(poly)
    assert s["volume_cc"] == pytest.approx(4 / 3 * np.pi * 15.0 ** 3 / 1000, rel=0.01) and s["space"] == "LPS"
    assert s["triangles"] == poly.GetNumberOfPolys() > 1000
    path = write_surface(poly, tmp_path / "s.vtk")
    head = path.read_bytes()[:120].split(b"\n")
    assert head[0] == b"# vtk DataFile Version 4.2" and head[1].decode() == HEADER and "SPACE=LPS" in HEADER
    reader = vtk.vtkPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    np.testing.assert_allclose(vtk_to_numpy(reader.GetOutput().GetPoints().GetData()), pts, atol=1e-4)


def test_a_gland_cut_by_the_volume_edge_still_gives_a_closed_surface():
    grid = _oblique_grid(size=(30, 30, 30), spacing=(1.0, 1.0, 1.0))
    mask, _ = _ball(grid, (2, 15, 15), 8.0)  # runs out of the volume at i = 0
    assert mask[:, :, 0].any()
    poly = segmentation_surface(mask, grid)
    assert _open_edges(poly) == 0
    assert surface_summary(poly)["volume_cc"] < 4 / 3 * np.pi * 8.0 ** 3 / 1000  # only the part inside


def test_empty_or_mismatched_masks():
    grid = _oblique_grid(size=(10, 11, 12), spacing=(1.0, 1.0, 1.0))
    assert segmentation_surface(np.zeros((12, 11, 10), np.uint8), grid) is None
    with pytest.raises(DC2Error, match="does not match its grid"):
        segmentation_surface(np.ones((10, 11, 12), np.uint8), grid)


def test_a_rough_labelmap_gives_a_smooth_surface_that_keeps_its_volume():
    """A ball whose boundary voxels are flipped at random (as a segmentation made frame by frame is
    rough) gives about a sphere's area, not the rough surface's, and the labelmap's volume."""
    grid = _oblique_grid(size=(120, 120, 120), spacing=(0.2, 0.2, 0.2))
    mask, centre = _ball(grid, (60, 60, 60), 9.0)
    k, j, i = np.mgrid[0:120, 0:120, 0:120]
    r = np.linalg.norm(np.stack([i, j, k], -1) * 0.2 - 12.0, axis=-1)
    rng = np.random.default_rng(3)
    rough = np.where(np.abs(r - 9.0) < 0.6, rng.random(mask.shape) < 0.5, mask).astype(np.uint8)
    s = surface_summary(segmentation_surface(rough, grid))
    assert s["area_cm2"] == pytest.approx(4 * np.pi * 9.0 ** 2 / 100, rel=0.05)
    assert s["volume_cc"] == pytest.approx(rough.sum() * grid.voxel_volume_mm3 / 1000, rel=0.02)
    assert s["triangles"] < 30000  # on 0.4 mm blocks, not the 0.2 mm voxels
    unsmoothed = surface_summary(segmentation_surface(rough, grid, smoothing_mm=0))
    assert unsmoothed["area_cm2"] > 1.3 * s["area_cm2"]


def test_a_single_voxel_has_no_surface_and_none_is_written(tmp_path):
    """A speck far below the working size is blurred away: no surface (and the writer skips the file)."""
    from dc2core.report import _write_surface

    grid = _oblique_grid(size=(20, 20, 20), spacing=(0.15, 0.15, 0.15))
    speck = np.zeros((20, 20, 20), np.uint8)
    speck[10, 10, 10] = 1
    assert segmentation_surface(speck, grid) is None
    assert _write_surface(speck, grid, tmp_path / "s.vtk") is None and not (tmp_path / "s.vtk").exists()


def test_a_hollow_gland_keeps_its_cavity_out_of_the_volume():
    """A ball with a cavity: the cavity's wall faces into the cavity, so the mesh encloses the shell's
    volume (AutoOrientNormals turned each piece outward and added the cavity: +15 % in a red team)."""
    grid = _oblique_grid(size=(80, 80, 80), spacing=(0.5, 0.5, 0.5))
    outer, centre = _ball(grid, (40, 40, 40), 14.0)
    inner, _ = _ball(grid, (40, 40, 40), 7.0)
    shell = outer & (1 - inner)
    poly = segmentation_surface(shell, grid)
    s = surface_summary(poly)
    assert s["volume_cc"] == pytest.approx(shell.sum() * grid.voxel_volume_mm3 / 1000, rel=0.03)
    pts = vtk_to_numpy(poly.GetPoints().GetData()).astype(float)
    n = vtk_to_numpy(poly.GetPointData().GetNormals())
    r = np.linalg.norm(pts - centre, axis=1)
    radial = np.sum(n * (pts - centre), axis=1)
    assert np.all(radial[r > 10.5] > 0) and np.all(radial[r < 10.5] < 0)  # out of the shell on both walls
