"""Off-screen pictures of reconstructions (pyvista / VTK through EGL, no display needed)."""
from __future__ import annotations

import os

import numpy as np


def _pyvista():
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def image_data(array: np.ndarray, grid):
    """(nz, ny, nx) array on a Grid -> pyvista.ImageData with origin, spacing and direction."""
    pv = _pyvista()
    img = pv.ImageData(dimensions=tuple(int(s) for s in grid.size), spacing=tuple(float(s) for s in grid.spacing),
                       origin=tuple(float(s) for s in grid.origin))
    img.direction_matrix = np.asarray(grid.direction, float)
    img.point_data["values"] = np.ascontiguousarray(array, dtype=np.float32).ravel(order="C")
    return img


def render_panels(panels: list[dict], path, *, window=(1600, 700)) -> str:
    """Render side-by-side panels, each ``{"title", "volume", "grid", "segmentation" (optional)}``.

    Each panel shows three orthogonal slices of the volume (grey) and the prostate surface (red);
    with ``"trajectory"`` ((T, 3) world mm of the frame centres) the path (yellow), and with
    ``"tube_mm"`` ((T,) radii) its 90 % uncertainty tube (translucent blue).
    """
    pv = _pyvista()
    plotter = pv.Plotter(shape=(1, len(panels)), off_screen=True, window_size=list(window))
    for k, panel in enumerate(panels):
        plotter.subplot(0, k)
        img = image_data(panel["volume"], panel["grid"])
        centre = np.asarray(img.center)
        vals = panel["volume"][panel["volume"] > 0]
        clim = (0.0, float(np.percentile(vals, 99.5))) if vals.size else (0.0, 1.0)
        for normal in ("x", "y", "z"):
            sl = img.slice(normal=normal, origin=centre)
            if sl.n_points:
                plotter.add_mesh(sl, cmap="gray", clim=clim, show_scalar_bar=False)
        seg = panel.get("segmentation")
        if seg is not None and seg.any():
            surf = image_data(seg.astype(np.float32), panel["grid"]).contour([0.5])
            if surf.n_points:
                plotter.add_mesh(surf.smooth(n_iter=30), color="red", opacity=0.6)
        path_mm = panel.get("trajectory")
        if path_mm is not None and len(path_mm) > 1:
            line = pv.lines_from_points(np.asarray(path_mm, float))
            plotter.add_mesh(line, color="yellow", line_width=3)
            radii = panel.get("tube_mm")
            if radii is not None and np.max(radii) > 0:
                line.point_data["radius"] = np.maximum(np.asarray(radii, float), 1e-3)
                tube = line.tube(scalars="radius", absolute=True, n_sides=16)
                plotter.add_mesh(tube, color="dodgerblue", opacity=0.25)
        plotter.add_text(panel["title"], font_size=11)
        plotter.camera_position = "iso"
        if k:
            plotter.link_views()
    plotter.screenshot(str(path))
    plotter.close()
    return str(path)
