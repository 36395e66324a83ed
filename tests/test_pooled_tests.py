"""benchmarks.pooled_tests: Table I's paired t-tests over the test cases of several datasets."""
import json

import numpy as np
import pytest

from benchmarks import pooled_tests as pt
from dc2core.metrics import paired_ttest


def write_eval(d, names, drift, dist):
    d.mkdir(parents=True)
    rows = [{"case": n, "drift_rate_percent": float(a), "distance_error_mm": float(b)}
            for n, a, b in zip(names, drift, dist)]
    (d / "cases.json").write_text(json.dumps(rows))
    return d


@pytest.fixture
def evals(tmp_path):
    rng = np.random.default_rng(0)
    out = {}
    for k in range(2):  # two datasets of 5 test cases; their case names overlap on purpose
        names = [f"p{i:04d}" for i in range(5)]
        b = rng.uniform(10, 20, 5)
        a = b - 1.0 + rng.normal(0, 0.5, 5)
        out.setdefault("B", []).append((write_eval(tmp_path / f"b{k}", names, b, b / 3), b))
        out.setdefault("A", []).append((write_eval(tmp_path / f"a{k}", names, a, a / 3), a))
    return out


def test_pooled_pairs_cases_by_dataset_and_name(evals, tmp_path, capsys):
    rows = [f"A={','.join(str(d) for d, _ in evals['A'])}", f"B (N = 2)={','.join(str(d) for d, _ in evals['B'])}"]
    out = tmp_path / "p.md"
    assert pt.main(["--row", *rows, "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("10 test cases pooled from 2 dataset(s) (5 + 5)")
    a = np.concatenate([v for _, v in evals["A"]])
    b = np.concatenate([v for _, v in evals["B"]])
    p = paired_ttest(a, b).pvalue
    line = next(ln for ln in text.splitlines() if ln.startswith("| A | B (N = 2) |"))
    assert f"{(a - b).mean():+.2f}, {p:.2g}" in line  # all 10 pairs, none merged by their shared names
    assert "| B (N = 2) |" in capsys.readouterr().out
    assert f"| A | B (N = 2) | {int((a < b).sum())} of 10 |" in text


def test_pooled_refuses_mismatched_rows(evals, tmp_path, capsys):
    a = [str(d) for d, _ in evals["A"]]
    b = [str(d) for d, _ in evals["B"]]
    assert pt.main(["--row", f"A={a[0]},{a[1]}", f"B={b[0]}"]) == 2
    assert "same number of evaluation folders" in capsys.readouterr().err
    other = write_eval(tmp_path / "other", ["x1", "x2"], [1, 2], [1, 2])
    assert pt.main(["--row", f"A={a[0]}", f"B={other}"]) == 2
    assert "do not hold the same cases" in capsys.readouterr().err
    assert pt.main(["--row", f"A={a[0]}", f"B={b[0]}", "--focus", "C"]) == 2
    assert "is not a --row label" in capsys.readouterr().err
    assert pt.main(["--row", f"A={a[0]}", f"A={b[0]}"]) == 2
    assert "same label" in capsys.readouterr().err
    assert pt.main(["--row", f"A={tmp_path / 'none'}"]) == 2
    assert "not a readable `dc2 evaluate` output folder" in capsys.readouterr().err
    assert pt.main(["--row", str(tmp_path)]) == 2
    assert "expected LABEL=EVAL_DIR" in capsys.readouterr().err
