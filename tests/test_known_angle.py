"""benchmarks.known_angle: the estimated tilt scaled to a sweep's known angle, on a `dc2 evaluate`
folder written by the real command on a tiny dataset (the fixture of test_drift_attribution)."""
import json

import numpy as np
import pytest

from benchmarks import known_angle as ka
from test_drift_attribution import evaluated, tilt_sweep  # noqa: F401 - the shared fixture


def test_the_true_angle_removes_a_tilt_scale_error():
    true = tilt_sweep(lever=0.0)  # a tilt about the image origin: the angle carries the whole motion
    est = true.copy()
    est[:, 3] *= 0.6
    r = ka.angle_case(true, est, spacing=(0.4, 0.4), frame_shape=(200, 160), errors=[0.0, 2.0, -2.0])
    assert r["as estimated"] > 5.0 and r["given"][0] == pytest.approx(0.0, abs=1e-3)
    assert r["angle_true_deg"] == pytest.approx(abs(true[:, 3].sum()), rel=1e-3)
    assert 0 < r["given"][1] < r["as estimated"] and 0 < r["given"][2] < r["as estimated"] and all(r["applied"])
    no_tilt = est * [1, 1, 1, 0, 1, 1]
    r = ka.angle_case(true, no_tilt, spacing=(0.4, 0.4), frame_shape=(200, 160), errors=[0.0])
    assert r["applied"] == [False] and r["given"][0] == r["as estimated"]  # refused: kept as estimated


def test_on_an_evaluation_folder(evaluated, tmp_path, capsys):  # noqa: F811
    data, ev = evaluated
    md = tmp_path / "k.md"
    assert ka.main(["--data", str(data), "--eval", f"lin={ev}", "--error", "0", "3", "--out", str(md)]) == 0
    res = json.loads(md.with_suffix(".json").read_text())[0]
    cases = {c["case"]: c for c in json.loads((ev / "cases.json").read_text())}
    for r in res["cases"]:
        assert r["as estimated"] == pytest.approx(cases[r["case"]]["drift_rate_percent"], rel=1e-4)
        assert r["errors_deg"] == ([0.0, 3.0] if r["case"] == "c2" else [0.0, -3.0])  # every other sweep +, then -
    assert res["mean"]["+-0"] < res["mean"]["as estimated"] and res["mean"]["applied +-0"] == 2
    assert "| lin |" in md.read_text() and "angle off by +-3 deg" in capsys.readouterr().out
    assert ka.main(["--data", str(data), "--eval", str(tmp_path)]) == 2  # not an evaluation folder
