"""Whether the sweep imaged the whole gland (dc2core.segmentation.confidence.coverage): the
geometry of the thresholds, the figures on known masks, the trust reasons, and the bundled
network through `dc2 compound` on a fan sweep that stops inside the gland and on a freehand
sweep that crosses it."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dc2core.segmentation.confidence import cap_fraction, coverage, segmentation_confidence
from dc2core.trust import MAX_END_AREA_RATIO, MAX_FIELD_EDGE_FRACTION, PARTIAL_COVERAGE, coverage_reasons, verdict


def _ellipsoid_stack(t=41, h=64, w=64, z0=-1.0, z1=1.0, cy=32.0, cx=32.0, r=20.0):
    """Masks of a sphere of radius ``r`` px cut by frames at z in [z0, z1] (units of the radius)."""
    yy, xx = np.mgrid[:h, :w]
    out = []
    for z in np.linspace(z0, z1, t):
        rr = r * np.sqrt(max(1 - z * z, 0.0))
        out.append((yy - cy) ** 2 + (xx - cx) ** 2 <= rr * rr if rr > 0 else np.zeros((h, w), bool))
    return np.stack(out)


def test_cap_fraction_is_the_volume_beyond_the_cut_of_an_ellipsoid():
    assert cap_fraction(0.0) == 0.0 and cap_fraction(1.0) == pytest.approx(0.5)
    # numerically: a unit sphere cut where its section is ratio r of the largest, the part beyond
    z = np.linspace(-1, 1, 200001)
    section = 1 - z ** 2
    for r in (0.2, 0.5, 0.8):
        zc = np.sqrt(1 - r)
        assert cap_fraction(r) == pytest.approx(section[z >= zc].sum() / section.sum(), abs=1e-3)
    # the trust threshold is 10 % of the gland beyond that end
    assert cap_fraction(MAX_END_AREA_RATIO) == pytest.approx(0.10, abs=0.002)


def test_a_round_section_cut_by_a_straight_edge():
    """MAX_FIELD_EDGE_FRACTION: a disc with 10 % of its area cut off by a straight line has about
    24 % of its outline on the cut."""
    theta = 1.627  # the central angle of a segment of 10 % of the disc: (theta - sin theta) / 2 pi
    assert (theta - np.sin(theta)) / (2 * np.pi) == pytest.approx(0.10, abs=1e-3)
    chord = 2 * np.sin(theta / 2)
    assert chord / (chord + 2 * np.pi - theta) == pytest.approx(MAX_FIELD_EDGE_FRACTION, abs=0.005)


def test_a_sweep_across_the_whole_gland_starts_and_ends_outside_it():
    cov = coverage(_ellipsoid_stack())
    # the first and last 3 of 41 frames: sections 0, 0.10 and 0.19 of the largest
    assert cov["end_area_ratio"] == [pytest.approx(0.096, abs=0.01)] * 2 and cov["field_edge_fraction"] is None
    assert coverage_reasons(cov) == []


def test_a_sweep_that_stops_in_the_middle_of_the_gland():
    cov = coverage(_ellipsoid_stack(z0=-1.0, z1=0.0))
    first, last = cov["end_area_ratio"]
    assert first < 0.1 and last > 0.95
    reasons = coverage_reasons(cov)
    assert len(reasons) == 1 and PARTIAL_COVERAGE in reasons[0] and "last frames" in reasons[0]
    assert "first" not in reasons[0] and "lower bound" in reasons[0]
    # both ends inside: both named
    both = coverage_reasons(coverage(_ellipsoid_stack(z0=-0.3, z1=0.3)))
    assert len(both) == 1 and "first and last frames" in both[0]


def test_a_stray_blob_at_the_sweeps_start_is_not_the_gland():
    g = _ellipsoid_stack()
    g[:3, 2:8, 2:8] = True  # a false positive in the first frames, apart from the gland
    assert coverage(g)["end_area_ratio"][0] == pytest.approx(0.096, abs=0.01)
    # a gland (largest blob) present at the start is seen
    g2 = _ellipsoid_stack(z0=-0.2, z1=1.0)
    assert coverage(g2)["end_area_ratio"][0] > 0.9


def test_outlines_drawn_on_every_fourth_frame_are_taken_whole():
    """Given outlines (largest=False): a user who drew every 4th frame of a sweep that stops inside
    the gland is told so; the largest-blob rule, for the network, would keep one middle frame."""
    part = _ellipsoid_stack(z0=-1.0, z1=0.3)  # the largest section mid-sweep, 0.91 of it at the end
    sparse = np.zeros_like(part)
    sparse[::4] = part[::4]
    sparse[-1] = part[-1]
    assert coverage(sparse, largest=False)["end_area_ratio"][1] > MAX_END_AREA_RATIO
    assert coverage(sparse)["end_area_ratio"][1] < MAX_END_AREA_RATIO  # one frame's blob: not the sweep's end


def test_the_gland_on_the_fields_edge():
    h, w = 64, 64
    field = np.zeros((h, w), bool)
    field[4:50, 6:58] = True  # the image ends 50 rows down
    inside = coverage(_ellipsoid_stack(cy=26.0, r=15.0), field=field)
    assert inside["field_edge_fraction"] == 0.0
    cut = coverage(_ellipsoid_stack(cy=48.0, r=15.0), field=field)  # its lower half below the image
    assert cut["field_edge_fraction"] > MAX_FIELD_EDGE_FRACTION
    reasons = coverage_reasons(cut)
    assert any("imaging field's edge" in r for r in reasons)
    # the field is resized to the masks' resolution: the same at half the size
    half = coverage(_ellipsoid_stack(h=32, w=32, cy=24.0, cx=16.0, r=7.5), field=field)
    assert half["field_edge_fraction"] > MAX_FIELD_EDGE_FRACTION
    # nothing found: nothing to say
    none = coverage(np.zeros((5, h, w), bool), field=field)
    assert none == {"end_area_ratio": None, "field_edge_fraction": None} and coverage_reasons(none) == []


def test_a_sure_segmentation_of_part_of_the_gland_is_doubtful():
    part = _ellipsoid_stack(z0=-1.0, z1=0.0)
    conf = segmentation_confidence(part.astype(np.float32) * 0.98 + 0.01)
    assert conf["margin"] > 0.9  # the network is sure of what it saw
    seg = {"confidence": conf, "coverage": coverage(part)}
    v = verdict({"trajectory": "tracked", "segmentation": seg, "prostate_volume_cc": 30.0})
    assert v["verdict"] == "doubtful" and len(v["reasons"]) == 1 and PARTIAL_COVERAGE in v["reasons"][0]
    # given outlines (no confidence) are judged the same way
    assert verdict({"segmentation": {"coverage": coverage(part)}})["verdict"] == "doubtful"
    # the whole gland stays ok; reports without the figure (older files) too
    whole = _ellipsoid_stack()
    assert verdict({"segmentation": {"confidence": conf, "coverage": coverage(whole)}})["verdict"] == "ok"
    assert verdict({"segmentation": {"confidence": conf}, "prostate_volume_cc": 30.0})["verdict"] == "ok"
    # a few stray frames at the sweep's end, where the network found no gland to speak of: that
    # is the reason, not the coverage (the NwirePhantom recording of PLUS, a water tank, gives this)
    stray = np.zeros((97, 64, 64), np.float32)
    stray[-4:, 20:30, 20:30] = 0.99
    c = segmentation_confidence(stray)
    reasons = verdict({"segmentation": {"confidence": c, "coverage": coverage(stray >= 0.5)}})["reasons"]
    assert len(reasons) == 1 and "found a gland in only 4 %" in reasons[0]


def test_full_resolution_outlines_are_subsampled_to_the_same_figures():
    small = coverage(_ellipsoid_stack(z0=-1.0, z1=0.2))
    big = coverage(np.repeat(np.repeat(_ellipsoid_stack(z0=-1.0, z1=0.2), 8, axis=1), 8, axis=2))  # 512 x 512
    assert big["end_area_ratio"] == pytest.approx(small["end_area_ratio"], abs=0.03)


@pytest.mark.parametrize("probe_family, partial", [("abdominal", True), (None, False)])
def test_the_bundled_network_tells_a_fan_that_stops_in_the_gland(tmp_path, probe_family, partial):
    """A simulated sweep (seed 9100, its first patient: the families benchmark's p0000) through
    `dc2 compound --no-masks`: the abdominal probe's fan covers 46 % of the gland and starts and
    ends in it; the freehand sweep of the default probes crosses the whole gland."""
    from dc2core.cli import main
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest
    from dc2core.simulate import simulate_dataset
    from dc2core.simulate.probe import family_motion

    motion, reversals = family_motion(probe_family, None, None)  # the abdominal probe's own fan sweep
    simulate_dataset(tmp_path / "d", 1, 1, 9100, frames=(60, 100), height=240, width=320, appearance="classic",
                     probe_family=probe_family, motion=motion, reversals=reversals)
    row = read_manifest(tmp_path / "d")[0]
    truth = coverage(read_sweep(row["path"], masks=row["mask_path"]).masks.astype(bool))
    assert (max(truth["end_area_ratio"]) > 0.9) == partial  # what the sweep is, from its true masks
    assert main(["compound", str(row["path"]), "--no-masks", "--out", str(tmp_path / "o"),
                 "--progress-format", "none"]) == 0
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    cov = rep["segmentation"]["coverage"]
    assert cov["field_edge_fraction"] == pytest.approx(0.0, abs=0.02)
    assert (max(cov["end_area_ratio"]) > MAX_END_AREA_RATIO) == partial
    assert any(PARTIAL_COVERAGE in r for r in rep["trust"]["reasons"]) == partial
