"""Speckle statistics and out-of-plane decorrelation of the simulator (small frames, fast)."""
import numpy as np
import pytest

from dc2core.simulate import ProbeConfig
from dc2core.simulate.measure import RAYLEIGH_SNR, elevational_decorrelation, envelope_snr, motion_statistics
from dc2core.simulate.probe import PROBE_RANGES
from dc2core.simulate import simulate_sweep


def test_envelope_snr_is_rayleigh():
    res = envelope_snr(ProbeConfig(), height=128, width=160)
    assert abs(res.mean - RAYLEIGH_SNR) < 0.12, res


@pytest.fixture(scope="module")
def decor():
    return elevational_decorrelation(ProbeConfig(), distances_mm=np.linspace(0, 2.5, 11), n_bands=3,
                                     height=128, width=160)


def test_correlation_falls_monotonically_with_elevation(decor):
    c = decor.correlation
    assert np.allclose(c[:, 0], 1.0)
    # monotone down to where the curve reaches the noise floor
    for row in c:
        head = row[: int(np.argmax(row < 0.15)) or len(row)]
        assert np.all(np.diff(head) < 0.03), row
    assert c[:, -1].max() < 0.35


def test_half_correlation_distance_plausible(decor):
    # pymust with a corrected elevation Fresnel term: 0.75-1.2 mm; brief: about 0.5-1.5 mm
    assert np.all((decor.half_distance_mm > 0.4) & (decor.half_distance_mm < 1.8)), decor.half_distance_mm
    # narrowest near the elevation focus (25 mm), wider in the near and far field
    k = int(np.argmin(np.abs(decor.depths_mm - ProbeConfig().elevation_focus_mm)))
    assert decor.half_distance_mm[k] == pytest.approx(decor.half_distance_mm.min())


def test_motion_magnitudes_are_a_few_tenths():
    poses = [simulate_sweep(s, n_frames=60, height=32, width=40).poses for s in range(3)]
    st = motion_statistics(poses)
    for k in ("tx", "ty", "tz"):
        assert st[k]["mean_abs"] < 0.6, (k, st[k])
    for k in ("ax", "ay", "az"):
        assert st[k]["mean_abs"] < 0.7, (k, st[k])
    # the sweep's tilt (ax) dominates the rotations
    assert st["ax"]["mean_abs"] > max(st["ay"]["mean_abs"], st["az"]["mean_abs"])


def test_probe_settings_drawn_within_documented_ranges():
    sw = simulate_sweep(11, n_frames=2, height=32, width=40)
    for k, (lo, hi) in PROBE_RANGES.items():
        assert lo <= sw.meta["probe"][k] <= hi, k


def test_in_plane_motion_shifts_the_speckle():
    """Known answer: moving the probe 4 pixels along x moves the speckle 4 pixels left."""
    probe = ProbeConfig()
    sw0 = simulate_sweep(0, n_frames=1, probe=probe, height=96, width=128)
    s = sw0.spacing[0]
    rest = np.eye(4)
    rest[1, 3] = -probe.radius_mm
    moved = rest.copy()
    moved[0, 3] = 4 * s
    sw = simulate_sweep(0, n_frames=2, probe=probe, height=96, width=128, homogeneous=True, noise=False,
                        poses=np.stack([rest, moved]))
    a = sw.frames[0].astype(float)
    b = sw.frames[1].astype(float)
    ys, xs = slice(38, 67), slice(45, 83)          # the middle of the fan, 20-40 mm deep
    shifted = np.corrcoef(a[ys, xs].ravel(), np.roll(b, 4, axis=1)[ys, xs].ravel())[0, 1]
    unshifted = np.corrcoef(a[ys, xs].ravel(), b[ys, xs].ravel())[0, 1]
    assert shifted > 0.85 and unshifted < 0.3, (shifted, unshifted)


def test_same_patient_same_gland_across_sweeps():
    a = simulate_sweep(1, n_frames=3, height=32, width=40, patient_seed=77)
    b = simulate_sweep(2, n_frames=3, height=32, width=40, patient_seed=77)
    assert a.meta["prostate_cc"] == b.meta["prostate_cc"] and a.meta["patient_id"] == b.meta["patient_id"]
    assert not np.allclose(a.poses, b.poses)
