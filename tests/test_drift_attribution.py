"""benchmarks.drift_attribution: each DOF and each sweep's totals of an estimate put right in turn,
on a `dc2 evaluate` folder written by the real command on a tiny dataset."""
import json

import numpy as np
import pytest

from benchmarks import drift_attribution as da
from dc2core.geometry import integrate
from dc2core.sweep import Sweep


def tilt_sweep(n=14, lever=30.0, seed=0):
    """(n-1, 6) motions of a tilt about an axis ``lever`` mm above the origin, with some jitter."""
    rng = np.random.default_rng(seed)
    p = np.zeros((n - 1, 6))
    p[:, 3] = -0.4 + 0.05 * rng.normal(size=n - 1)
    p[:, 2] = lever * np.radians(p[:, 3])
    p[:, 0] = 0.02 * rng.normal(size=n - 1)
    return p


def test_effective_lever_of_a_pure_tilt():
    assert da.effective_lever_mm(tilt_sweep(lever=42.0)) == pytest.approx(42.0)
    flat = np.zeros((10, 6))
    flat[:, 2] = 0.2
    assert np.isnan(da.effective_lever_mm(flat))  # no tilt: no lever


def test_columns_put_right_what_they_name():
    true = tilt_sweep(lever=20.0)
    est = true.copy()
    est[:, 3] *= 1.5  # the tilt 50 % too large, everything else right
    r = da.attribute_case(true, est, spacing=(0.4, 0.4), frame_shape=(200, 160))["drift_rate_percent"]
    assert r["as estimated"] > 5.0
    for k in ("ax", "out-of-plane", "ax total", "tz + ax totals"):
        assert r[k] == pytest.approx(0.0, abs=1e-6), k
    assert r["tz"] == pytest.approx(r["as estimated"]) and r["in-plane"] == pytest.approx(r["as estimated"])


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """A 4-sweep dataset (2 train, 2 test) and `dc2 evaluate --method linear` on it."""
    from dc2core.cli import main
    from dc2core.io import write_plus_metafile

    root = tmp_path_factory.mktemp("attr")
    rng = np.random.default_rng(3)
    lines = ["case,patient,split,path"]
    for k, split in enumerate(["train", "train", "test", "test"]):
        poses = integrate(tilt_sweep(lever=15.0 + 10 * k, seed=k))
        frames = rng.integers(0, 255, size=(len(poses), 40, 32), dtype=np.uint8)
        write_plus_metafile(Sweep(frames, (0.5, 0.5), poses=poses, name=f"c{k}"), root / f"c{k}.igs.mha")
        lines.append(f"c{k},p{k},{split},c{k}.igs.mha")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    out = root / "eval"
    assert main(["evaluate", "--method", "linear", "--data", str(root), "--out", str(out), "--no-plots",
                 "--progress-format", "none"]) == 0
    return root, out


def test_on_an_evaluation_folder(evaluated, tmp_path, capsys):
    data, ev = evaluated
    md = tmp_path / "a.md"
    assert da.main(["--data", str(data), "--eval", str(ev), f"Linear (N = 2)={ev}", "--out", str(md)]) == 0
    res = json.loads(md.with_suffix(".json").read_text())[0]
    cases = {c["case"]: c for c in json.loads((ev / "cases.json").read_text())}
    assert sorted(r["case"] for r in res["cases"]) == sorted(cases) == ["c2", "c3"]
    for r in res["cases"]:  # integrated again as estimated: the evaluation's own drift rate
        want = cases[r["case"]]["drift_rate_percent"]
        assert r["drift_rate_percent"]["as estimated"] == pytest.approx(want, rel=1e-4)  # the CSV has 6 digits
        assert r["lever_true_mm"] == pytest.approx(15.0 + 10 * int(r["case"][1:]), rel=1e-6)
        assert r["drift_rate_percent"]["out-of-plane"] < r["drift_rate_percent"]["as estimated"]
    # linear motion: one lever, the training mean's, for every sweep
    assert res["lever_estimated_mm"][0] == pytest.approx(res["lever_estimated_mm"][1])
    assert "| linear |" in md.read_text() and "| linear |" in capsys.readouterr().out
    assert "| Linear (N = 2) |" in md.read_text()


def test_the_benchmark_report_section(evaluated, tmp_path):
    """paper_tables' section: its rows' labels; a row without motion files is left out."""
    data, ev = evaluated
    text = da.attribution_section(data, {"Linear Motion": ev, "Not run": tmp_path / "none"})
    assert "| Linear Motion |" in text and "Not run" not in text
    assert da.attribution_section(data, {"Not run": tmp_path / "none"}) == ""


def test_bad_folders_fail_with_a_message(evaluated, tmp_path, capsys):
    data, ev = evaluated
    assert da.main(["--data", str(data), "--eval", str(tmp_path)]) == 2
    assert "not a `dc2 evaluate` output folder" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.csv").write_text("case,patient,split,path\nzz,p,test,zz.igs.mha\n")
    assert da.main(["--data", str(other), "--eval", str(ev)]) == 2
    assert "case c2 is not in" in capsys.readouterr().err
    bad = tmp_path / "bad"
    (bad / "motion").mkdir(parents=True)
    (bad / "cases.json").write_text(json.dumps([{"case": "c2"}]))
    (bad / "motion" / "c2.csv").write_text("a,b\n1,2\n")
    assert da.main(["--data", str(data), "--eval", str(bad)]) == 2
    assert "expected the columns" in capsys.readouterr().err
    (bad / "motion" / "c2.csv").unlink()
    assert da.main(["--data", str(data), "--eval", str(bad)]) == 2
    assert "no such motion file" in capsys.readouterr().err
    (bad / "cases.json").write_text("{not json")
    assert da.main(["--data", str(data), "--eval", str(bad)]) == 2
    assert "not the case list" in capsys.readouterr().err


def driven_result(tmp_path, n=8):
    """An attribution result whose tilt-total ratio is exp(0.02 * pivot), with each sweep's CASE.json."""
    rng = np.random.default_rng(5)
    cases = []
    for k in range(n):
        pivot, noise = 25.0 + 6.0 * k, float(rng.uniform(-60, -45))
        (tmp_path / f"c{k}.json").write_text(json.dumps({
            "probe": {"center_frequency_mhz": 6.5, "noise_db": noise, "name": "fixed"},
            "sweep": {"pivot_mm": pivot, "n_reversals": 0, "reversed": True}}))
        cases.append({"case": f"c{k}", "tilt_total_ratio": float(np.exp(0.02 * pivot)), "lever_true_mm": pivot - 3.0,
                      "tilt_true_deg": -20.0 - 2.0 * (k % 3)})
    return {"label": "x", "cases": cases}


def test_drivers_rank_the_settings_the_error_follows(tmp_path):
    res = driven_result(tmp_path)
    d = da.drivers(res, tmp_path)
    names = [x["name"] for x in d]
    assert names[:2] == ["sweep.pivot_mm", "truth.lever_mm"] or names[:2] == ["truth.lever_mm", "sweep.pivot_mm"]
    assert d[0]["r"] == pytest.approx(1.0) and d[0]["n"] == 8
    assert "truth.tilt_abs_deg" in names and "probe.noise_db" in names
    # what the dataset fixed (one frequency, no reversals) or is not a number is not a driver
    assert not {"probe.center_frequency_mhz", "sweep.n_reversals", "probe.name", "sweep.reversed"} & set(names)
    assert [abs(x["r"]) for x in d] == sorted((abs(x["r"]) for x in d), reverse=True)
    md = da.markdown([{**res, "mean_drift_rate_percent": {k: 1.0 for k in da.COLUMNS}, "lever_true_mm": [0, 1],
                       "lever_estimated_mm": [0, 1], "lever_correlation": 0.0, "drivers": d,
                       "cases": [{**c, "true_std": [0.1] * 6} for c in res["cases"]]}], tmp_path, 3)
    row = [ln for ln in md.splitlines() if ln.startswith("| x | 8 |")]
    assert len(row) == 1 and "+1.00" in row[0] and row[0].count("|") == 6


def test_drivers_without_the_simulation_settings(tmp_path):
    res = driven_result(tmp_path)
    for k, c in enumerate(res["cases"]):
        c.update(frames=60 + 7 * (k % 3), pixel_mm=0.4, depth_mm=70.0)
    (tmp_path / "c3.json").unlink()  # one sweep not simulated (or its file gone): no settings, the rest stays
    names = [x["name"] for x in da.drivers(res, tmp_path)]
    assert names[0] == "truth.lever_mm" and "sweep_file.frames" in names
    assert not any(n.startswith(("probe.", "sweep.")) for n in names)
    assert not {"sweep_file.pixel_mm", "sweep_file.depth_mm"} & set(names)  # the same for every sweep
    assert da.drivers({"cases": res["cases"][:3]}, tmp_path) is None  # too few sweeps to correlate


def test_drivers_option(evaluated, tmp_path, capsys):
    data, ev = evaluated  # 2 test sweeps: too few to correlate, so no drivers table
    md = tmp_path / "a.md"
    assert da.main(["--data", str(data), "--eval", str(ev), "--out", str(md)]) == 0
    assert "What the tilt-total error follows" not in md.read_text()
    res = json.loads(md.with_suffix(".json").read_text())[0]
    assert res["drivers"] is None
    assert [c["frames"] for c in res["cases"]] == [14, 14] and res["cases"][0]["pixel_mm"] == 0.5
    assert res["cases"][0]["depth_mm"] == pytest.approx(40 * 0.5)
    with pytest.raises(SystemExit):
        da.main(["--data", str(data), "--eval", str(ev), "--drivers", "-1"])
    assert "--drivers must be >= 0" in capsys.readouterr().err
