"""Real PLUS recordings (../shared/data/plus, PLUS's own test data) as PLUS users have them.

PLUS is not installable here, so its answers are computed in these tests from PLUS's published
formulas (PlusLib / IGSIO source, read, not copied): the image-to-reference chain
``inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe`` applied to pixel indices, the output
grid of ``SetOutputExtentFromFrameList`` and the nearest-neighbour paste of
``vtkIGSIOPasteSliceIntoVolume``.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from dc2core.compounding import CompoundConfig, compound
from dc2core.errors import SweepError
from dc2core.io import plus_imaging_field, read_calibration, read_plus_settings, read_sweep, require_metric_spacing
from mhafactory import PLUS_DATA

MHA = PLUS_DATA / "NwirePhantomFreehand.igs.mha"
NRRD = PLUS_DATA / "NwirePhantomFreehand.igs.nrrd"
XML = PLUS_DATA / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"


def _plus_chain(path: Path) -> np.ndarray:
    """(T, 4, 4) PLUS's ImageToReference, from the raw header text and the XML matrix (no dc2core)."""
    head = path.read_bytes()[:400_000].decode("latin-1")
    cal = re.search(r'From="Image" To="Probe"\s+Matrix="([^"]+)"', XML.read_text()).group(1)
    c = np.array(cal.split(), dtype=float).reshape(4, 4)
    out = []
    for k in range(97):
        mats = {}
        for name in ("ProbeToTracker", "ReferenceToTracker"):
            m = re.search(rf"Seq_Frame{k:04d}_{name}Transform\s*:?=\s*([^\n]+)", head).group(1)
            mats[name] = np.array(m.split(), dtype=float).reshape(4, 4)
        out.append(np.linalg.inv(mats["ReferenceToTracker"]) @ mats["ProbeToTracker"] @ c)
    return np.stack(out)


@pytest.fixture(scope="module")
def sweep():
    return read_sweep(MHA, calibration=XML)


def test_chain_is_plus_image_to_reference(sweep):
    assert sweep.n_frames == 97 and sweep.frames.shape == (97, 616, 820) and sweep.meta["world"] == "Reference"
    assert sweep.meta["pose_source"] == "ImageToProbe[calibration] + ProbeToTracker + inv(ReferenceToTracker)"
    assert sweep.spacing == pytest.approx(read_calibration(XML).spacing) and not sweep.meta["spacing_placeholder"]
    cols = [0, 1, 3]  # how pixels (z = 0) map; the elevation column is unit length in DC2
    np.testing.assert_allclose(sweep.pixel_to_world()[..., cols], _plus_chain(MHA)[..., cols], atol=1e-9)
    r = sweep.poses[:, :3, :3]
    assert np.abs(np.einsum("tji,tjk->tik", r, r) - np.eye(3)).max() < 1e-4  # poses stay rigid
    assert sweep.meta["calibration"]["max_corner_displacement_mm"] == pytest.approx(0.619, abs=0.001)
    assert np.ptp(sweep.timestamps) == pytest.approx(355.783014 - 345.627957)


def test_nrrd_recording_reads_like_the_metafile(sweep):
    n = read_sweep(NRRD, calibration=read_calibration(XML))
    assert n.meta["format"] == "plus-nrrd" and np.array_equal(n.frames, sweep.frames)
    np.testing.assert_allclose(n.pixel_to_world()[..., [0, 1, 3]], _plus_chain(NRRD)[..., [0, 1, 3]], atol=1e-9)
    np.testing.assert_allclose(n.poses, sweep.poses, atol=1e-12)
    np.testing.assert_allclose(n.timestamps, sweep.timestamps)


def test_without_calibration_placeholder_spacing_is_marked_and_refused_for_metric_work():
    with pytest.raises(SweepError, match="ProbeToTracker transforms but no ImageToProbe calibration: pass --calibration"):
        read_sweep(MHA)
    for path in (MHA, NRRD):
        s = read_sweep(path, tracking="optional")  # what sensorless reconstruction asks for
        assert s.poses is None and s.spacing == (1.0, 1.0) and s.meta["spacing_placeholder"] is True
        assert "no ImageToProbe calibration" in s.meta["tracking_unusable"]
        with pytest.raises(SweepError) as info:
            require_metric_spacing(s)
        msg = str(info.value)
        assert "--pixel-spacing" in msg and "--calibration" in msg and "\n" not in msg and path.name in msg
    ok = read_sweep(MHA, tracking="optional", spacing=(0.078, 0.074))
    assert require_metric_spacing(ok) is ok and not ok.meta["spacing_placeholder"]
    cal = read_sweep(NRRD, tracking="ignore", calibration=XML)
    assert require_metric_spacing(cal) is cal and cal.poses is None and cal.image_affine is not None


def _blobs(frame, field):
    f = np.where(field, frame, 0).astype(np.float64)
    lab, n = ndimage.label(f > 120)
    sizes = ndimage.sum(np.ones_like(f), lab, range(1, n + 1))
    keep = [i + 1 for i in range(n) if sizes[i] >= 8]
    return np.array(ndimage.center_of_mass(f, lab, keep)).reshape(-1, 2)  # (row, col)


def test_nwire_phantom_wires_come_out_straight_parallel_and_at_their_spacing(sweep):
    """The fCal phantom's wires E3-e3 (20, y, 5), E4-e4 (20, y, 0), K3-k3 (50, y, 5) and K4-k4 (50, y, 0)
    mm are straight, parallel lines: their echoes, mapped through the full chain, must be too,
    5 mm apart in a layer pair and 30 mm apart between the E and K wires."""
    st = read_plus_settings(XML)
    field = plus_imaging_field(st, sweep.shape)
    a = sweep.pixel_to_world()
    pts = []
    for k in range(sweep.n_frames):
        for r, c in _blobs(sweep.frames[k], field):
            pts.append((a[k] @ [c, r, 0.0, 1.0])[:3])
    pts = np.array(pts)
    lines = {}
    for name, (x, y) in {"E3": (13.6, -115.7), "E4": (13.9, -121.0), "K3": (-16.3, -118.2), "K4": (-16.2, -123.1)}.items():
        sel = pts[(np.abs(pts[:, 0] - x) < 3) & (np.abs(pts[:, 1] - y) < 2)]
        assert len(sel) > 40, name
        centre = sel.mean(axis=0)
        _, _, vt = np.linalg.svd(sel - centre)
        d = vt[0] * np.sign(vt[0][2])
        off = (sel - centre) - np.outer((sel - centre) @ d, d)
        assert np.sqrt((off ** 2).sum(axis=1).mean()) < 0.5, name  # straight within half a millimetre
        assert np.ptp((sel - centre) @ d) > 20, name  # and seen over most of its 40 mm
        lines[name] = (centre, d)

    def gap(a_, b_):
        (ca, da), (cb, _) = lines[a_], lines[b_]
        w = cb - ca
        return np.linalg.norm(w - (w @ da) * da)

    for a_, b_ in (("E3", "E4"), ("K3", "K4"), ("E3", "K3"), ("E4", "K4")):
        assert np.degrees(np.arccos(min(1.0, lines[a_][1] @ lines[b_][1]))) < 2.5
    assert gap("E3", "E4") == pytest.approx(5.0, abs=0.3) and gap("K3", "K4") == pytest.approx(5.0, abs=0.3)
    assert gap("E3", "K3") == pytest.approx(30.0, abs=0.6) and gap("E4", "K4") == pytest.approx(30.0, abs=0.6)


def _plus_grid(a, clip_origin, clip_size, shape, spacing):
    """PLUS's SetOutputExtentFromFrameList: origin = min of the clip corners mapped, extent = round."""
    h, w = shape
    x0, x1 = max(0, clip_origin[0]), min(w - 1, clip_origin[0] + clip_size[0])
    y0, y1 = max(0, clip_origin[1]), min(h - 1, clip_origin[1] + clip_size[1])
    corners = np.array([[x0, y0, 0, 1], [x0, y1, 0, 1], [x1, y0, 0, 1], [x1, y1, 0, 1.0]])
    world = np.einsum("tij,cj->tci", a, corners)[..., :3].reshape(-1, 3)
    lo, hi = world.min(axis=0), world.max(axis=0)
    return lo, np.rint((hi - lo) / spacing).astype(int) + 1


def _plus_nearest_mean(frames, a, field, origin, spacing, size):
    """vtkIGSIOPasteSliceIntoVolume, nearest neighbour, mean (in float: PLUS rounds to the input type)."""
    rows, cols = np.nonzero(field)
    px = np.stack([cols, rows, np.zeros_like(rows), np.ones_like(rows)]).astype(np.float64)
    total = np.zeros(size[::-1])
    count = np.zeros(size[::-1])
    for k in range(len(frames)):
        v = ((a[k] @ px)[:3].T - origin) / spacing
        idx = np.floor(v + 0.5).astype(int)
        inside = ((idx >= 0) & (idx < size)).all(axis=1)
        i, j, kk = idx[inside].T
        np.add.at(total, (kk, j, i), frames[k][rows[inside], cols[inside]])
        np.add.at(count, (kk, j, i), 1.0)
    return np.divide(total, count, out=np.zeros_like(total), where=count > 0), count


def test_compound_gives_the_volume_plus_would(sweep):
    st = read_plus_settings(XML)
    assert st["clip_rectangle_origin_px"] == [167, 62] and st["clip_rectangle_size_px"] == [495, 488]
    assert (st["output_spacing_mm"], st["interpolation"], st["compounding"]) == ([0.5, 0.5, 0.5], "linear", "mean")
    sub = sweep.subset(slice(0, 97, 6)).with_(field=plus_imaging_field(st, sweep.shape))
    a = sub.pixel_to_world()
    sp = np.array(st["output_spacing_mm"])
    origin, size = _plus_grid(a, st["clip_rectangle_origin_px"], st["clip_rectangle_size_px"], sub.shape, sp)
    cfg = CompoundConfig(interpolation="nearest", compounding="mean", fill_holes_mm=0.0, spacing_mm=0.5,
                         oriented=False, margin_mm=0.0)
    vol = compound(sub, config=cfg)
    g = vol.grid
    np.testing.assert_allclose(g.direction, np.eye(3))  # PLUS's volume axes are the Reference's
    np.testing.assert_allclose(g.origin, origin, atol=1e-6)  # the same lattice: well within half a voxel
    assert all(0 <= n - m <= 1 for n, m in zip(g.size, size))  # PLUS rounds the far end, DC2 covers it
    corners = np.array([[167, 62, 0, 1], [167, 550, 0, 1], [662, 62, 0, 1], [662, 550, 0, 1.0]])
    far = np.einsum("tij,cj->tci", a, corners)[..., :3].reshape(-1, 3).max(axis=0)
    assert (0 <= g.origin + (np.array(g.size) - 1) * sp - far).all()  # the farthest pixel is inside the grid
    assert (g.origin + (np.array(g.size) - 1) * sp - far < sp).all()  # by less than a voxel
    ref, count = _plus_nearest_mean(sub.frames, a, sub.field, origin, sp, np.array(g.size))
    same = count == vol.coverage
    assert same.mean() > 0.9999  # the same voxels filled (a tie at exactly .5 may round either way)
    np.testing.assert_allclose(vol.image[same], ref[same], atol=1e-4)  # with the same values
    rigid_only = compound(sub.with_(image_affine=None), config=cfg, grid=g)  # the calibration made rigid
    assert np.count_nonzero(rigid_only.coverage != vol.coverage) > 0.05 * np.count_nonzero(vol.coverage)
