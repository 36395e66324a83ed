"""Probe families and the opt-in sweep kinds: the default simulator is unchanged bit for bit,
a family fixes its probe, a fan sweep is a tilt about the lateral axis, long reversals go back."""
import hashlib
import json

import numpy as np
import pytest
from sim_pins import digest, matches

from dc2core.cli import main
from dc2core.errors import DC2Error
from dc2core.geometry import poses_to_params
from dc2core.simulate import simulate_sweep
from dc2core.simulate.case import plan_case, probe_for_family
from dc2core.simulate.dataset import plan_dataset
from dc2core.simulate.motion import fan_pivot_range
from dc2core.simulate.probe import FAMILY_EXAM_RANGES, HARDWARE_SETTINGS, PROBE_FAMILIES, family_motion, fan_geometry
from dc2core.sweep import check_rigid


def test_default_simulator_is_bit_identical():
    """Digests of the simulator before families and sweep kinds existed (commit d410f01)."""
    from dc2core.simulate import ProbeConfig

    assert matches(simulate_sweep(5, n_frames=6, height=48, width=64), "default")  # (sim_pins: per CPU)
    probe = ProbeConfig(center_frequency_mhz=5)
    assert digest(simulate_sweep(7, n_frames=5, height=40, width=48, probe=probe)) == "10782aaadab07479"
    specs = plan_dataset(3, 2, 11, frames=(5, 9), height=40, width=48)
    key = repr([(s.name, s.patient, s.split, s.seed, s.patient_seed, s.n_frames) for s in specs])
    assert hashlib.sha256(key.encode()).hexdigest()[:16] == "7ea895aae426c5ca"
    # a family's case draws from its own stream: the seeds of a dataset do not move
    fam = plan_dataset(3, 2, 11, frames=(5, 9), height=40, width=48, probe_family="abdominal", motion="fan")
    assert [(s.seed, s.n_frames) for s in fam] == [(s.seed, s.n_frames) for s in specs]


@pytest.mark.parametrize("name", sorted(PROBE_FAMILIES))
def test_family_fixes_its_probe(name):
    fam = PROBE_FAMILIES[name]
    a, b = probe_for_family(name, 1, height=96, width=128), probe_for_family(name, 2, height=96, width=128)
    for k in set(HARDWARE_SETTINGS) | set(fam.settings):
        assert getattr(a, k) == getattr(b, k)
    for k, v in fam.settings.items():
        assert getattr(a, k) == v
    for k, (lo, hi) in FAMILY_EXAM_RANGES.items():
        assert lo <= getattr(a, k) <= hi
    assert a.gain_db != b.gain_db  # the per-exam grey levels still vary
    lo, _ = fan_pivot_range(a.radius_mm, a.fan_angle_deg / 2)
    top = a.radius_mm * np.cos(np.radians(min(a.fan_angle_deg / 2, 90)))
    assert -lo < top  # a fan sweep's axis lies behind the topmost imaged point


def test_families_differ_in_pixel_spacing_and_beam():
    sp = {n: fan_geometry(probe_for_family(n, 0)).spacing[0] for n in PROBE_FAMILIES}
    assert len({round(v, 3) for v in sp.values()}) == len(sp)
    assert PROBE_FAMILIES["abdominal"].motion == "fan" and PROBE_FAMILIES["endocavity"].motion == "freehand"


def test_family_motion_defaults():
    assert family_motion(None, None, None) == (None, None)
    assert family_motion("endocavity", None, None) == (None, None)  # the original sweep model, bit for bit
    assert family_motion("abdominal", None, None) == ("fan", 1)
    assert family_motion("abdominal", "freehand", 0) == ("freehand", 0)
    with pytest.raises(DC2Error, match="unknown probe family"):
        family_motion("nope", None, None)


def test_fan_sweep_is_a_tilt_about_the_lateral_axis():
    probe = probe_for_family("abdominal", 3)
    plan = plan_case(3, 150, probe=probe, motion="fan", reversals=0)
    p = poses_to_params(plan.frame_to_world)
    check_rigid(plan.frame_to_world)
    assert plan.sweep.kind == "fan" and plan.sweep.long_reversals == 0
    assert np.abs(p[:, 3]).mean() > 3 * np.abs(p[:, [4, 5]]).mean(0).max()  # ax dominates the rotation
    # the axis is close to the image top: the first rows hardly move out of plane, the deepest do
    top_z = np.abs(p[:, 2]).mean()
    h = plan.geom.height
    deep = np.abs(p[:, 2] + np.sin(np.radians(p[:, 3])) * (h - 1) * plan.geom.spacing[1]).mean()
    assert deep > 4 * top_z
    free = poses_to_params(plan_case(3, 150, probe=probe).frame_to_world)
    assert np.abs(free[:, 2]).mean() > 2 * top_z  # the freehand sweep's lever is long: tz is large


def test_long_reversals_go_back():
    p = poses_to_params(plan_case(8, 200, motion="fan", reversals=2,
                                  probe=probe_for_family("endocavity", 8)).frame_to_world)
    main_sign = np.sign(np.median(p[:, 3]))
    back = np.sign(p[:, 3]) == -main_sign
    assert back.mean() > 0.15  # two reversals of 10-25 % of the sweep
    # some stretch of at least 15 consecutive gaps runs backwards
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], back.astype(int), [0]]))))[::2]
    assert runs.max() >= 15
    with pytest.raises(DC2Error, match="reversals"):
        plan_case(8, 20, reversals=9)
    with pytest.raises(DC2Error, match="sweep kind"):
        plan_case(8, 20, motion="zigzag")


def test_family_case_renders_small_and_sane():
    s = simulate_sweep(2, n_frames=4, height=40, width=48, probe=probe_for_family("abdominal", 2, height=40, width=48),
                       motion="fan", reversals=1)
    assert s.frames.shape == (4, 40, 48) and s.frames[:, s.field].mean() > 20 and s.frames[:, ~s.field].max() == 0
    assert s.meta["sweep"]["kind"] == "fan" and s.meta["probe"]["radius_mm"] == 40.0


def test_cli_family(tmp_path, capsys):
    out = tmp_path / "a.igs.mha"
    small = ["--frames", "3", "--height", "32", "--width", "40", "--progress-format", "none"]
    assert main(["simulate", "--out", str(out), "--probe-family", "microconvex", *small]) == 0
    side = json.loads((tmp_path / "a.json").read_text())
    assert side["probe_family"] == "microconvex" and side["probe"]["center_frequency_mhz"] == 9.0
    assert "kind" not in side["sweep"]  # the family sweeps freehand: the original model
    assert main(["simulate", "--out", str(tmp_path / "b.igs.mha"), "--probe-family", "microconvex",
                 "--default-probe", *small]) == 2
    assert "give one" in capsys.readouterr().err
    assert not (tmp_path / "b.igs.mha").exists()
    ds = tmp_path / "ds"
    assert main(["simulate-dataset", "--out", str(ds), "--patients", "1", "--frames", "3", "--height", "32",
                 "--width", "40", "--probe-family", "abdominal", "--progress-format", "none"]) == 0
    params = json.loads((ds / "dataset.json").read_text())
    assert params["probe_family"] == "abdominal" and params["motion"] == "fan" and params["reversals"] == 1
    case = json.loads((ds / "p0000_s00.json").read_text())
    assert case["probe_family"] == "abdominal" and case["sweep"]["kind"] == "fan"
    plain = tmp_path / "plain"
    assert main(["simulate-dataset", "--out", str(plain), "--patients", "1", "--frames", "3", "--height", "32",
                 "--width", "40", "--progress-format", "none"]) == 0
    assert not {"probe_family", "motion", "reversals"} & set(json.loads((plain / "dataset.json").read_text()))
    assert main(["simulate-dataset", "--out", str(tmp_path / "x"), "--patients", "1", "--one-probe",
                 "--probe-family", "abdominal"]) == 2
