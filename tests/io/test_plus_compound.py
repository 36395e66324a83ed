"""Compounding a PLUS recording with a non-rigid calibration puts pixels where PLUS puts them.

Known answer: PLUS maps pixel (col c, row r) of frame t to
``inv(ReferenceToTracker_t) @ ProbeToTracker_t @ ImageToProbe @ (c, r, 0, 1)`` with ImageToProbe
as the device set gives it (scale folded in, not a rotation). A bright pixel must land there.
"""
from __future__ import annotations

import numpy as np
import pytest

from dc2core.compounding import CompoundConfig, compound, compound_masks
from dc2core.io import read_calibration, read_sweep
from mhafactory import device_set_xml, make_mha, mat_str, rigid, sheared_calibration

H, W, T = 100, 150, 3
POINTS = [(17, 23), (99, 149)]  # (row, col): one inside, one at the far corner, where the shear moves most


@pytest.fixture()
def recording(tmp_path):
    cal = sheared_calibration(shear=0.03, stretch=0.02)
    ref = rigid(5)
    p2t = [ref @ rigid(k) for k in range(T)]
    ff = [{"ProbeToTrackerTransform": mat_str(p2t[k]), "ProbeToTrackerTransformStatus": "OK",
           "ReferenceToTrackerTransform": mat_str(ref), "ReferenceToTrackerTransformStatus": "OK",
           "ImageStatus": "OK"} for k in range(T)]
    frames = np.zeros((T, H, W), np.uint8)
    for r, c in POINTS:
        frames[0, r, c] = 200
    path = make_mha(tmp_path / "rec.igs.mha", frames, ff)
    xml = device_set_xml(tmp_path / "devset.xml", cal)
    plus = [np.linalg.inv(ref) @ p2t[k] @ cal for k in range(T)]  # PLUS's ImageToReference
    return path, xml, plus, cal


def _world(plus, r, c):
    return (plus @ np.array([c, r, 0.0, 1.0]))[:3]


def test_linear_splat_centroid_is_plus_point(recording):
    path, xml, plus, cal = recording
    s = read_sweep(path, calibration=xml).with_(field=np.ones((H, W), bool))
    assert s.image_affine is not None
    for r, c in POINTS:
        only = s.frames.copy()
        only[0] = 0
        only[0, r, c] = 200
        vol = compound(s.with_(frames=only), config=CompoundConfig(interpolation="linear", fill_holes_mm=0.0,
                                                                   spacing_mm=0.1))
        mass = vol.image.astype(np.float64) * vol.coverage  # = sum of w * value: the bright pixel's splat only
        k, j, i = np.nonzero(mass)
        centroid = (mass[k, j, i, None] * np.stack([i, j, k], 1)).sum(0) / mass[k, j, i].sum()
        got = vol.grid.to_world(centroid)
        np.testing.assert_allclose(got, _world(plus[0], r, c), atol=1e-6)
        rigid_only = (s.poses[0] @ np.diag([*s.spacing, 1, 1]) @ [c, r, 0, 1])[:3]
        if (r, c) == POINTS[1]:
            assert np.linalg.norm(rigid_only - got) > 0.1  # 0.22 mm: the full affine, not its rigid part


def test_nearest_voxel_is_plus_voxel_and_masks_follow(recording):
    path, xml, plus, _ = recording
    s = read_sweep(path, calibration=xml).with_(field=np.ones((H, W), bool))
    cfg = CompoundConfig(interpolation="nearest", fill_holes_mm=0.0, spacing_mm=0.1, oriented=False, margin_mm=0.0)
    vol = compound(s, config=cfg)
    lit = {tuple(v) for v in np.argwhere(vol.image > 0)}  # (k, j, i)
    want = {tuple(np.floor(vol.grid.to_index(_world(plus[0], r, c)) + 0.5).astype(int)[::-1]) for r, c in POINTS}
    assert lit == want
    rigid = compound(s.with_(image_affine=None), config=cfg, grid=vol.grid)  # the calibration made rigid
    assert {tuple(v) for v in np.argwhere(rigid.image > 0)} != want  # lands elsewhere: the check can fail
    corners = np.array([[0, 0], [0, W - 1], [H - 1, 0], [H - 1, W - 1]])
    world = np.array([_world(p, r, c) for p in plus for r, c in corners])
    np.testing.assert_allclose(vol.grid.origin, world.min(axis=0), atol=1e-9)  # PLUS's origin: no margin
    seg = compound_masks(s.frames > 0, s.poses, vol.grid, s.spacing, field=s.field, threshold=0.01,
                         close_holes=False, image_affine=s.image_affine)
    assert lit <= {tuple(v) for v in np.argwhere(seg)}


def test_rigid_calibration_reads_as_image_to_probe_did(recording, tmp_path):
    """A rigid device-set calibration gives no image_affine and the same sweep and volume as the
    mm calibration ``image_to_probe=`` with the spacing given apart."""
    path, _, _, _ = recording
    xml = device_set_xml(tmp_path / "rigid.xml", rigid(2) @ np.diag([0.1, 0.12, 1, 1]))
    a = read_sweep(path, calibration=xml)
    b = read_sweep(path, image_to_probe=rigid(2), spacing=(0.1, 0.12))
    assert a.image_affine is None and read_calibration(xml).is_rigid and a.spacing == pytest.approx(b.spacing)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-12)
    cfg = CompoundConfig(fill_holes_mm=0.0, spacing_mm=0.2)
    va, vb = compound(a, config=cfg), compound(b, config=cfg)
    assert va.grid.size == vb.grid.size
    np.testing.assert_allclose(va.grid.origin, vb.grid.origin, atol=1e-9)
    np.testing.assert_allclose(va.image, vb.image, atol=1e-5)
