"""benchmarks.compare_segmentation: two models' records of the same sweeps, paired."""
import json

import pytest

from benchmarks.compare_segmentation import main

COV_OK = {"end_area_ratio": [0.0, 0.0], "field_edge_fraction": 0.0}


def _rec(case, dice, *, seg=False, cov=False, imaged=1.0):
    return {"family": "classic", "case": case, "dice": dice, "seg_reason": seg, "coverage_reason": cov,
            "volume_reason": False, "volume_true_cc": 20.0 * imaged, "phantom_cc": 20.0, "true_coverage": COV_OK}


def _write(path, recs):
    path.write_text(json.dumps({"records": recs}))
    return str(path)


def test_pairs_by_sweep_and_counts_what_a_shipping_rule_reads(tmp_path, capsys):
    base = _write(tmp_path / "a.json", [_rec("p0", 0.60), _rec("p1", 0.80, seg=True), _rec("p2", 0.90, cov=True),
                                        _rec("p3", 0.66, cov=True, imaged=0.5)])
    cand = _write(tmp_path / "b.json", [_rec("p3", 0.72), _rec("p2", 0.91), _rec("p1", 0.79), _rec("p0", 0.75)])
    assert main(["--pair", "s", base, cand]) == 0
    out = capsys.readouterr().out
    assert "| s | 4 | 0.740 | 0.792 | 3 / 1 |" in out  # paired by case, not by position
    assert "| below 0.7 | 2 | 0 |" in out and "| below 0.7 without reason | 1 | 0 |" in out
    assert "| good with segmentation reason | 1 | 0 |" in out
    assert "| coverage false alarms | 1 | 0 |" in out  # p3's reason is true: it imaged half the gland


def test_refuses_records_of_other_sweeps_and_an_unknown_pool(tmp_path):
    a = _write(tmp_path / "a.json", [_rec("p0", 0.6)])
    b = _write(tmp_path / "b.json", [_rec("p9", 0.6)])
    with pytest.raises(SystemExit, match="do not hold the same sweeps"):
        main(["--pair", "s", a, b])
    with pytest.raises(SystemExit):
        main(["--pair", "s", a, a, "--pool", "t"])
