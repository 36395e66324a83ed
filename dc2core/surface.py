"""The segmentation's closed surface as a mesh in the volume's world (LPS, mm): ``prostate_surface.vtk``.

Surface-based MRI fusion (and most fusion software that takes a prostate contour) wants the
gland as a triangle mesh in the same patient coordinates as the volume. The labelmap is averaged
over blocks of about 0.5 mm (its fine voxels, 0.15-0.25 mm at 480 x 640, would give a million
triangles), smoothed by a Gaussian of 1 mm std (a segmentation made frame by frame and compounded
is rough at that scale: unsmoothed, its surface has twice the area), and
contoured (flying edges) at the level that keeps the labelmap's volume (a blur alone would shrink a
curved gland by about std² / radius, 3 std² / radius² of its volume: 8 % for a 6 mm ball). On a 21 cc gland of 480 x 640
frames: 46 k triangles, the labelmap's volume to 0.03 %, 0.13 s (``python -m benchmarks.surface_mesh``). It is computed on the grid's own
axes in mm (so the smoothing sees true distances on anisotropic voxels) and then moved into the world
by the grid's direction and origin, the same mapping as the image's (:class:`dc2core.compounding.Grid`).
The labelmap is padded, so the surface is closed where the gland touches the volume's edge.

The file is VTK legacy polydata, version 4.2 (read by VTK 6 and later, ParaView, ITK-SNAP, 3D
Slicer, pyvista, meshio), with ``SPACE=LPS`` in its header line: 3D Slicer reads that as LPS (its
default for models since 4.11) and shows the model on the volume.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DC2Error

#: Std (mm) of the Gaussian the labelmap is smoothed with before its surface is taken.
SMOOTHING_MM = 1.0
#: The labelmap is first averaged over blocks of about this size (mm).
WORKING_MM = 0.5
#: Where the smoothed labelmap's surface is taken: the level that keeps its volume, within these.
LEVEL_RANGE = (0.3, 0.7)
#: Header line written into the file (3D Slicer looks for ``SPACE=LPS`` / ``SPACE=RAS`` in it).
HEADER = "DC2 prostate surface, world coordinates in mm, SPACE=LPS"


def segmentation_surface(mask: np.ndarray, grid, *, smoothing_mm: float = SMOOTHING_MM,
                         working_mm: float = WORKING_MM):
    """The closed surface of ``mask != 0`` ((nz, ny, nx) on ``grid``) as a ``vtkPolyData`` of
    triangles in world mm (LPS), with point normals pointing out; None when the mask is empty.
    (VTK's modules are imported one by one: ``import vtk`` loads all of them, 0.8 s here.)

    ``working_mm``: the labelmap is first averaged over blocks of about this size (a whole number
    of voxels per axis; none for voxels already that coarse); ``smoothing_mm``: the std of the
    Gaussian that then smooths it (0: none). The surface is taken at the level of the smoothed
    labelmap that encloses the labelmap's own volume (0.5 without smoothing; held within
    ``LEVEL_RANGE``), because a blur alone would shrink a curved gland by about std² / radius."""
    import scipy.ndimage as ndi
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkCommonCore import VTK_FLOAT
    from vtkmodules.vtkCommonDataModel import vtkImageData, vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D, vtkPolyDataNormals

    m = np.asarray(mask)  # nonzero = the gland; no copy of the whole grid (a long sweep's is large)
    if m.dtype.kind not in "buif":
        m = m.astype(np.uint8)
    if m.shape != tuple(grid.shape):
        raise DC2Error(f"segmentation shape {m.shape} does not match its grid {tuple(grid.shape)}")
    if not m.any():
        return None
    if not (np.isfinite(smoothing_mm) and smoothing_mm >= 0 and np.isfinite(working_mm) and working_mm > 0):
        raise DC2Error(f"surface smoothing and working size must be >= 0 and > 0 mm, got {smoothing_mm}, {working_mm}")
    sp = np.asarray(grid.spacing, float)[::-1]  # (z, y, x), as the array
    f = np.maximum(1, np.round(working_mm / sp)).astype(int)  # voxels per block, per axis
    zs = np.flatnonzero(m.reshape(m.shape[0], -1).any(axis=1))  # the bounding box, by projections
    slab = m[zs[0]:zs[-1] + 1]  # (np.nonzero of a whole 480 x 640 sweep's grid took most of the time)
    ys = np.flatnonzero(slab.any(axis=(0, 2)))
    xs = np.flatnonzero(slab[:, ys[0]:ys[-1] + 1].any(axis=(0, 1)))
    lo = np.array([zs[0], ys[0], xs[0]])
    hi = np.array([zs[-1], ys[-1], xs[-1]]) + 1
    n_blocks = -(-(hi - lo) // f)
    sub = np.zeros(tuple(n_blocks * f), np.uint8)  # one byte a voxel: the crop of a long sweep is large
    sub[tuple(slice(0, h - l) for l, h in zip(lo, hi))] = m[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] != 0
    frac = (sub.reshape(n_blocks[0], f[0], n_blocks[1], f[1], n_blocks[2], f[2]).sum(axis=(1, 3, 5), dtype=np.uint32)
            .astype(np.float32) / float(np.prod(f)))
    bsp = sp * f  # the blocks' spacing (z, y, x)
    sigma = smoothing_mm / bsp
    pad = int(np.ceil(3 * sigma.max())) + 1  # room for the blur: the surface closes inside the padding
    frac = np.pad(frac, pad)
    level = 0.5
    if smoothing_mm > 0:
        mass = float(frac.sum())  # the labelmap's volume, in blocks (the blur keeps it)
        frac = ndi.gaussian_filter(frac, sigma, mode="constant", truncate=3.0).astype(np.float32)
        # a blur moves a curved surface inwards (by about std^2 / radius): the level that keeps the
        # labelmap's volume instead of 0.5, within limits (a thin sheet's blur has no such level)
        k = int(round(mass))
        if 0 < k < frac.size:
            level = float(np.clip(np.partition(frac.ravel(), frac.size - k)[frac.size - k], LEVEL_RANGE[0],
                                  LEVEL_RANGE[1]))
    # block b's centre, in voxels of the grid: lo + b f + (f - 1) / 2; padded blocks start pad blocks before
    start = lo + (f - 1) / 2.0 - pad * f
    img = vtkImageData()
    img.SetDimensions(frac.shape[2], frac.shape[1], frac.shape[0])
    img.SetSpacing(*bsp[::-1])
    img.SetOrigin(*(start * sp)[::-1])  # on the grid's own axes, mm: index (i, j, k) at spacing * (i, j, k)
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(np.ascontiguousarray(frac).ravel(order="C"), deep=True,
                                                             array_type=VTK_FLOAT))
    contour = vtkFlyingEdges3D()
    contour.SetInputData(img)
    contour.SetValue(0, level)
    contour.ComputeGradientsOff()
    contour.ComputeNormalsOff()
    contour.ComputeScalarsOff()
    contour.Update()
    raw = contour.GetOutput()
    if raw.GetNumberOfPolys() == 0:  # a speck below the working size, blurred away
        return None
    # flying edges winds every triangle the same way relative to the field's gradient, so one sign
    # for the whole mesh: a cavity's wall stays oriented into the cavity (AutoOrientNormals would
    # turn each piece outward on its own, and add an enclosed cavity's volume instead of taking it off)
    tri = numpy_support.vtk_to_numpy(raw.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    p = numpy_support.vtk_to_numpy(raw.GetPoints().GetData()).astype(np.float64)
    signed = float(np.einsum("ij,ij->i", p[tri[:, 0]], np.cross(p[tri[:, 1]], p[tri[:, 2]])).sum()) / 6.0
    normals = vtkPolyDataNormals()
    normals.SetInputData(raw)
    normals.ConsistencyOff()  # the contour's winding is kept
    normals.AutoOrientNormalsOff()
    normals.SplittingOff()
    normals.SetFlipNormals(signed < 0)  # out of the gland
    normals.Update()
    poly = vtkPolyData()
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
    from vtkmodules.vtkFiltersCore import vtkMassProperties, vtkTriangleFilter

    tri = vtkTriangleFilter()
    tri.SetInputData(poly)
    mass = vtkMassProperties()
    mass.SetInputConnection(tri.GetOutputPort())
    mass.Update()
    return {"points": int(poly.GetNumberOfPoints()), "triangles": int(poly.GetNumberOfPolys()),
            "volume_cc": float(f"{mass.GetVolume() / 1000.0:.5g}"),
            "area_cm2": float(f"{mass.GetSurfaceArea() / 100.0:.5g}"), "space": "LPS", "units": "mm"}


def write_surface(poly, path) -> Path:
    """Write ``poly`` as binary VTK legacy polydata (version 4.2) with the ``SPACE=LPS`` header."""
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter

    path = Path(path)
    writer = vtkPolyDataWriter()
    writer.SetInputData(poly)
    writer.SetFileName(str(path))
    writer.SetHeader(HEADER)
    writer.SetFileTypeToBinary()
    if hasattr(writer, "SetFileVersion"):
        writer.SetFileVersion(42)  # VTK 9 writes 5.1 by default, which VTK 8 and older readers refuse
    if not writer.Write():
        raise DC2Error("could not write the surface", path=path)
    return path
