"""The segmentation's closed surface as a mesh in the volume's world (LPS, mm): ``prostate_surface.vtk``.

Surface-based MRI fusion (and most fusion software that takes a prostate contour) wants the
gland as a triangle mesh in the same patient coordinates as the volume. The mesh is made the way
3D Slicer makes a segment's closed surface from its labelmap: discrete flying edges on the
labelmap (vertices half-way between inside and outside voxel centres), then a windowed-sinc
smoothing (20 iterations, pass band ``10 ** (-4 * smoothing)``, Slicer's default smoothing factor
0.5) and consistent outward normals. It is computed on the grid's own axes in mm (so the smoothing
sees true distances on anisotropic voxels) and then moved into the world by the grid's direction
and origin, the same mapping as the image's (:class:`dc2core.compounding.Grid`). The labelmap is
padded by one voxel, so the surface is closed where the gland touches the volume's edge.

The file is VTK legacy polydata, version 4.2 (read by VTK 6 and later, ParaView, ITK-SNAP, 3D
Slicer, pyvista, meshio), with ``SPACE=LPS`` in its header line: 3D Slicer reads that as LPS (its
default for models since 4.11) and shows the model on the volume.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DC2Error

#: Slicer's default closed-surface smoothing factor (Segmentations module).
SMOOTHING = 0.5
#: Header line written into the file (3D Slicer looks for ``SPACE=LPS`` / ``SPACE=RAS`` in it).
HEADER = "DC2 prostate surface, world coordinates in mm, SPACE=LPS"


def segmentation_surface(mask: np.ndarray, grid, *, smoothing: float = SMOOTHING):
    """The closed surface of ``mask != 0`` ((nz, ny, nx) on ``grid``) as a ``vtkPolyData`` of
    triangles in world mm (LPS), with point normals pointing out; None when the mask is empty."""
    import vtk
    from vtk.util import numpy_support

    m = np.asarray(mask) != 0
    if m.shape != tuple(grid.shape):
        raise DC2Error(f"segmentation shape {m.shape} does not match its grid {tuple(grid.shape)}")
    if not m.any():
        return None
    if not 0.0 <= smoothing <= 1.0:
        raise DC2Error(f"surface smoothing must be in [0, 1], got {smoothing}")
    nz = np.nonzero(m)
    lo = np.array([a.min() for a in nz])  # (z, y, x)
    hi = np.array([a.max() for a in nz]) + 1
    sub = np.pad(m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1).astype(np.uint8)
    sp = np.asarray(grid.spacing, float)
    img = vtk.vtkImageData()
    img.SetDimensions(sub.shape[2], sub.shape[1], sub.shape[0])
    img.SetSpacing(*sp)
    img.SetOrigin(*((lo[::-1] - 1) * sp))  # the grid's own axes: index (i, j, k) at spacing * (i, j, k)
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(sub.ravel(order="C"), deep=True,
                                                             array_type=vtk.VTK_UNSIGNED_CHAR))
    contour = vtk.vtkDiscreteFlyingEdges3D()
    contour.SetInputData(img)
    contour.SetValue(0, 1)
    contour.ComputeGradientsOff()
    contour.ComputeNormalsOff()
    contour.ComputeScalarsOff()
    last = contour
    if smoothing > 0:
        smooth = vtk.vtkWindowedSincPolyDataFilter()
        smooth.SetInputConnection(contour.GetOutputPort())
        smooth.SetNumberOfIterations(20)
        smooth.SetPassBand(10.0 ** (-4.0 * smoothing))
        smooth.BoundarySmoothingOff()
        smooth.FeatureEdgeSmoothingOff()
        smooth.NonManifoldSmoothingOn()
        smooth.NormalizeCoordinatesOn()
        last = smooth
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputConnection(last.GetOutputPort())
    normals.ConsistencyOn()
    normals.AutoOrientNormalsOn()  # outward, on a closed surface
    normals.SplittingOff()
    normals.Update()
    poly = vtk.vtkPolyData()
    poly.DeepCopy(normals.GetOutput())
    d = np.asarray(grid.direction, float)
    pts = numpy_support.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    world = pts @ d.T + np.asarray(grid.origin, float)  # the image's mapping: origin + D @ (spacing * ijk)
    poly.GetPoints().SetData(numpy_support.numpy_to_vtk(world, deep=True))
    n = poly.GetPointData().GetNormals()
    if n is not None:
        rotated = numpy_support.vtk_to_numpy(n).astype(np.float64) @ d.T
        arr = numpy_support.numpy_to_vtk(rotated.astype(np.float32), deep=True)
        arr.SetName(n.GetName() or "Normals")
        poly.GetPointData().SetNormals(arr)
    return poly


def surface_summary(poly) -> dict:
    """``report.json``'s ``surface``: triangles, points, the enclosed volume (cc) and area (cm²)."""
    import vtk

    tri = vtk.vtkTriangleFilter()
    tri.SetInputData(poly)
    mass = vtk.vtkMassProperties()
    mass.SetInputConnection(tri.GetOutputPort())
    mass.Update()
    return {"points": int(poly.GetNumberOfPoints()), "triangles": int(poly.GetNumberOfPolys()),
            "volume_cc": round(float(mass.GetVolume()) / 1000.0, 4),
            "area_cm2": round(float(mass.GetSurfaceArea()) / 100.0, 4), "space": "LPS", "units": "mm"}


def write_surface(poly, path) -> Path:
    """Write ``poly`` as binary VTK legacy polydata (version 4.2) with the ``SPACE=LPS`` header."""
    import vtk

    path = Path(path)
    writer = vtk.vtkPolyDataWriter()
    writer.SetInputData(poly)
    writer.SetFileName(str(path))
    writer.SetHeader(HEADER)
    writer.SetFileTypeToBinary()
    if hasattr(writer, "SetFileVersion"):
        writer.SetFileVersion(42)  # VTK 9 writes 5.1 by default, which VTK 8 and older readers refuse
    if not writer.Write():
        raise DC2Error("could not write the surface", path=path)
    return path
