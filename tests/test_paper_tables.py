"""The report code of benchmarks/paper_tables.py on fake evaluation results (formatting only)."""
import math
import tomllib

import numpy as np
import pytest

from benchmarks import paper_tables as pt


def fake_result(label, rng, drift=10.0, dice=0.8, n=6):
    cases = []
    for k in range(n):
        row = {"case": f"c{k}", "distance_error_mm": drift / 2 + rng.normal(0, 0.5),
               "frame_error_mm": 1 + rng.normal(0, 0.1), "final_drift_mm": drift + rng.normal(0, 1),
               "drift_rate_percent": drift + rng.normal(0, 1), "dice": dice + rng.normal(0, 0.01),
               "volume_error_cc": 3 + rng.normal(0, 0.2)}
        for d in pt.DOF:
            row[f"corr_{d}"] = float(np.clip(dice - 0.2 + rng.normal(0, 0.05), -1, 1))
            row[f"true_mean_{d}"] = float(rng.normal())
            row[f"pred_mean_{d}"] = row[f"true_mean_{d}"] + float(rng.normal(0, 0.1))
        cases.append(row)
    return {"label": label, "cases": cases}


@pytest.fixture
def results():
    rng = np.random.default_rng(0)
    return {"Linear Motion": fake_result("linear", rng, 40, 0.3), "DCL-Net": fake_result("dcl", rng, 12, 0.85),
            pt.REFERENCE: fake_result("dc2", rng, 9, 0.9)}


def test_metric_table_bold_best_and_pvalues(results):
    md = pt.metric_table(results)
    lines = md.split("\n")
    assert lines[0].startswith("| Method | Distance Error (mm)") and "p vs DC2-Net" in lines[0]
    assert len(lines) == 2 + 3
    dc2 = lines[-1]
    assert dc2.count("**") == 2 * 6  # best in every column
    assert "**" not in lines[2]
    assert "Drift Rate: " in lines[2] and dc2.endswith("— |")
    p = pt.pvalue_vs(results["Linear Motion"], results[pt.REFERENCE], "drift_rate_percent")
    assert p < 1e-3


def test_metric_table_leaves_out_missing_columns_and_nan():
    rng = np.random.default_rng(1)
    r = fake_result("x", rng)
    for c in r["cases"]:
        del c["dice"], c["volume_error_cc"]
    r["cases"][0]["final_drift_mm"] = float("nan")
    md = pt.metric_table({"A": r}, reference=None)
    assert "Dice" not in md and "p vs" not in md
    assert pt.mean_std(pt._values(r, "final_drift_mm").values())[2] == 5


def test_ablation_and_correlation_tables(results):
    abl = pt.ablation_table({(False, False, False): results["Linear Motion"], (True, True, True): results[pt.REFERENCE]})
    lines = abl.split("\n")
    assert lines[0].startswith("| Attention | L_corr | L_margin | Distance Error")
    assert lines[2].startswith("|  |  |  |") and lines[3].startswith("| ✓ | ✓ | ✓ |")
    assert len(lines[1].split("|")) == len(lines[0].split("|"))
    cor = pt.correlation_table({k: results[k] for k in ("DCL-Net", pt.REFERENCE)})
    assert cor.split("\n")[2].startswith("| tX | 0.6") and cor.split("\n")[-1].startswith("| Mean |")


def test_write_report_with_figures(results, tmp_path):
    rng = np.random.default_rng(2)
    margin = {(n, m): fake_result("s", rng, 10 + m) for n in (5, 7) for m in (0.1, 0.25, 1.0)}
    nstudy = {n: fake_result("s", rng, 10 + abs(n - 5)) for n in (3, 5, 7)}
    motions = {"DCL-Net": rng.normal(size=(20, 12)), pt.REFERENCE: rng.normal(size=(20, 12))}
    out = pt.write_report(tmp_path / "results.md", config_name="small", table1=results,
                          ablation={(True, True, True): results[pt.REFERENCE]}, margin_study=margin, n_study=nstudy,
                          motions=motions, fig6_case="c0", machine="test machine",
                          times={"simulate": {"seconds": 3600, "command": "dc2 simulate-dataset"}},
                          command="python -m benchmarks.paper_tables", dataset={"train": "4 cases"})
    text = out.read_text()
    for s in ("## Table I", "## Table III", "## Table IV", "## Fig. 4", "## Fig. 5", "## Fig. 6", "test machine",
              "1.00 h", "simulated", "train 4 cases"):
        assert s in text, s
    for png in ("fig4_margin_frames.png", "fig5_correlation.png", "fig6_motion.png"):
        assert (tmp_path / "results" / png).stat().st_size > 1000


def test_plan_deduplicates_and_writes_valid_configs():
    p = pt.plan(pt.CONFIGS["small"])
    names = set(p["runs"])
    assert p["table1"][pt.REFERENCE].name in names and "dc2net_n7_m0.25" in names
    assert len(names) == len(set(p["runs"].values()))
    assert p["ablation"][(True, True, True)] is p["table1"][pt.REFERENCE]
    for run in p["runs"].values():
        text = run.toml({}, {})
        d = tomllib.loads(text)
        assert d["model"]["n_frames"] == run.n_frames and math.isclose(d["train"]["margin"], run.margin)
    att = pt.Run("resnext", 5, attention=True)
    assert att.name == "resnext_n5_m0.25_att"
    assert tomllib.loads(att.toml({}, {}))["model"]["attention"] is True


def test_run_configs_load_as_training_configs(tmp_path):
    from dc2core.config import Config

    for run in pt.plan(pt.CONFIGS["small"])["runs"].values():
        f = tmp_path / f"{run.name}.toml"
        f.write_text(run.toml({}, {}))
        cfg = Config.from_toml(f, preset="small")
        assert cfg.model.method == run.method and cfg.model.n_frames == run.n_frames


def test_dry_run_lists_every_step(tmp_path, capsys):
    assert pt.main(["--config", "small", "--work", str(tmp_path / "w"), "--dry-run", "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "simulate-dataset --out" in err and "--patients" in err and "--method cnn2d" in err and "evaluate --method decorrelation" in err
    n_train = err.count("] train_")
    plan = pt.plan(pt.CONFIGS["small"])
    assert n_train == len(plan["runs"])
    # only the drift-vs-N half of the Fig. 4 study: the margin runs that are not also table rows drop out
    assert pt.main(["--config", "small", "--work", str(tmp_path / "w2"), "--dry-run", "--device", "cpu",
                    "--study", "frames"]) == 0
    err = capsys.readouterr().err
    margin_only = {r.name for r in plan["margin_study"].values()} - {r.name for r in plan["n_study"].values()} - {
        r.name for r in [*plan["table1"].values(), *plan["ablation"].values()] if not isinstance(r, str)}
    assert margin_only and err.count("] train_") == n_train - len(margin_only)
    assert not any(f"train_{m}:" in err for m in margin_only)


def test_finished_steps_are_skipped(tmp_path, monkeypatch):
    """A second run makes no `dc2` call: every step left its completion mark the first time."""
    import json
    from pathlib import Path

    calls = []

    def fake_dc2(self, name, args):
        calls.append(name)
        if args[0] in ("train", "evaluate"):
            out = Path(args[args.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            if args[0] == "train":
                (out / "best.safetensors").write_text("")
            else:
                (out / "summary.json").write_text(json.dumps(fake_result(name, np.random.default_rng(0))))

    monkeypatch.setattr(pt.Steps, "dc2", fake_dc2)
    argv = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "r.md"), "--device", "cpu"]
    assert pt.main(argv) == 0
    first = len(calls)
    assert first == 1 + 2 + 2 * len(pt.plan(pt.CONFIGS["small"])["runs"])  # simulate, 2 baselines, train+eval
    assert "## Table I" in (tmp_path / "r.md").read_text()
    assert pt.main(argv) == 0
    assert len(calls) == first
