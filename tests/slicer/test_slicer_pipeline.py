"""The module's whole non-Slicer path with the real dc2: frames as Slicer holds them (arrays +
per-frame IJKToRAS in RAS) -> export -> `dc2 compound` child -> outputs placed back in RAS.

Known answer: a disc drawn at the same pixel of every frame must come back, in the
reconstructed volume's RAS space, where Slicer showed it in the frames.
"""
import nibabel
import numpy as np
from slicer_testlib import REPO

from dc2core.geometry import params_to_matrix
from SlicerDC2Lib import export, results
from SlicerDC2Lib.runner import DC2Options, DC2Process, build_command



def _slicer_frames(n=14, h=36, w=44, sx=0.5, sy=0.5, step=0.7):
    """Frame arrays (1, H, W) with a disc at (row 18, col 22), and each frame's IJK -> world RAS
    (an oblique sweep: rotated, translated, stepping along the frame normal)."""
    yy, xx = np.mgrid[0:h, 0:w]
    disc = (yy - 18) ** 2 + (xx - 22) ** 2 <= 8 ** 2
    arrays, masks, mats = [], [], []
    base = params_to_matrix([30.0, -12.0, 45.0, 20.0, -15.0, 35.0])  # any rigid placement in RAS
    for t in range(n):
        f = np.full((h, w), 50, np.uint8)
        f[disc] = 220
        arrays.append(f[None])
        masks.append(disc.astype(np.uint8)[None])
        m = base @ params_to_matrix([0.0, 0.0, step * t, 0.0, 0.0, 0.0]) @ np.diag([sx, sy, 1.0, 1.0])
        mats.append(m)
    return arrays, masks, np.stack(mats), (sx, sy)


def test_disc_comes_back_where_slicer_showed_it(tmp_path):
    arrays, masks, ijk_to_world_ras, spacing = _slicer_frames()
    poses = export.frame_to_world_lps(ijk_to_world_ras, spacing)
    exported = export.write_sweep_file(tmp_path / "in", arrays, spacing, poses_lps=poses, masks=masks,
                                       name="slicer_sweep")
    out_dir = tmp_path / "out"
    cmd = build_command(exported.path, out_dir, DC2Options(command="compound"))
    result = DC2Process(cmd, cwd=REPO).wait(timeout=300)
    assert result.ok, result.error_text()
    out = results.collect_outputs(out_dir)
    assert out.segmentation is not None
    geom = results.read_geometry(out.segmentation)
    assert geom.same_grid(results.read_geometry(out.volume))
    lab = np.asarray(nibabel.load(str(out.segmentation)).dataobj) > 0  # (i, j, k) order
    centre_ras = (results.ijk_to_ras(geom) @ np.r_[np.argwhere(lab).mean(axis=0), 1.0])[:3]
    expected = np.mean([m @ [22.0, 18.0, 0.0, 1.0] for m in ijk_to_world_ras], axis=0)[:3]
    np.testing.assert_allclose(centre_ras, expected, atol=0.75)  # mm; voxels are 0.5 mm
    # and the volume agrees: the bright voxels have the same centre
    vol = np.asarray(nibabel.load(str(out.volume)).dataobj)
    bright = np.argwhere(vol > 150).mean(axis=0)
    np.testing.assert_allclose((results.ijk_to_ras(geom) @ np.r_[bright, 1.0])[:3], expected, atol=0.75)
