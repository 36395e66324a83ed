"""benchmarks/paper_report.py and paper_tables.py on fake evaluation results (formatting, plan, steps)."""
import math
import re
import tomllib

import numpy as np
import pytest

from benchmarks import paper_report as pr
from benchmarks import paper_tables as pt


def fake_result(label, rng, drift=10.0, dice=0.8, n=6):
    cases = []
    for k in range(n):
        row = {"case": f"c{k}", "distance_error_mm": drift / 2 + rng.normal(0, 0.5),
               "frame_error_mm": 1 + rng.normal(0, 0.1), "final_drift_mm": drift + rng.normal(0, 1),
               "drift_rate_percent": drift + rng.normal(0, 1), "dice": dice + rng.normal(0, 0.01),
               "volume_error_cc": 3 + rng.normal(0, 0.2)}
        for d in pr.DOF:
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
    md = pr.metric_table(results)
    lines = md.split("\n")
    assert lines[0].startswith("| Method | Distance Error (mm)") and "p vs DC2-Net" in lines[0]
    assert len(lines) == 2 + 3
    dc2 = lines[-1]
    assert dc2.count("**") == 2 * 6  # best in every column
    assert "**" not in lines[2]
    assert "Drift Rate: " in lines[2] and dc2.endswith("— |")
    p = pr.pvalue_vs(results["Linear Motion"], results[pt.REFERENCE], "drift_rate_percent")
    assert p < 1e-3


def test_pvalue_table_puts_each_new_row_against_every_other(results):
    rng = np.random.default_rng(3)
    results = {**results, "New": fake_result("new", rng, 5, 0.9)}
    lines = pr.pvalue_table(results, ["New", "absent"]).split("\n")
    assert lines[0].startswith("| Method | against | Drift Rate (%): difference, p")
    assert len(lines) == 2 + 3  # New against each of the three others; an absent focus row is skipped
    lin = next(ln for ln in lines if "| Linear Motion |" in ln)
    diff, p = (float(x) for x in lin.split("|")[3].split(","))
    d = [a["drift_rate_percent"] - b["drift_rate_percent"] for a, b in
         zip(results["New"]["cases"], results["Linear Motion"]["cases"])]
    assert diff == pytest.approx(np.mean(d), abs=0.006) and diff < 0
    assert p == pytest.approx(pr.pvalue_vs(results["New"], results["Linear Motion"], "drift_rate_percent"), rel=0.05)


def test_metric_table_leaves_out_missing_columns_and_nan():
    rng = np.random.default_rng(1)
    r = fake_result("x", rng)
    for c in r["cases"]:
        del c["dice"], c["volume_error_cc"]
    r["cases"][0]["final_drift_mm"] = float("nan")
    md = pr.metric_table({"A": r}, reference=None)
    assert "Dice" not in md and "p vs" not in md
    assert pr.mean_std(pr.case_values(r, "final_drift_mm").values())[2] == 5


def test_ablation_and_correlation_tables(results):
    abl = pr.ablation_table({(False, False, False): results["Linear Motion"], (True, True, True): results[pt.REFERENCE]})
    lines = abl.split("\n")
    assert lines[0].startswith("| Attention | L_corr | L_margin | Distance Error")
    assert lines[2].startswith("|  |  |  |") and lines[3].startswith("| ✓ | ✓ | ✓ |")
    assert len(lines[1].split("|")) == len(lines[0].split("|"))
    cor = pr.correlation_table({k: results[k] for k in ("DCL-Net", pt.REFERENCE)})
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
                          command="python -m benchmarks.paper_tables", dataset={"train": "4 cases"},
                          attribution="| estimator | as estimated |\n|---|---|\n| x | 1.0 |\n")
    text = out.read_text()
    for s in ("## Table I", "## Table III", "## Table IV", "## Fig. 4", "## Fig. 5", "## Fig. 6", "test machine",
              "1.00 h", "simulated", "train 4 cases", "## Where the drift comes from\n", "| x | 1.0 |"):
        assert s in text, s
    for png in ("fig4_margin_frames.png", "fig5_correlation.png", "fig6_motion.png"):
        assert (tmp_path / "results" / png).stat().st_size > 1000
    # sections written by hand below the marker survive a rewrite; the generated part is replaced
    from benchmarks.paper_report import KEEP_MARKER

    out.write_text(text.replace("test machine", "old machine") + f"\n{KEEP_MARKER}\n\n## Cross-probe\n\nby hand\n")
    pt.write_report(out, config_name="small", table1=results, ablation={(True, True, True): results[pt.REFERENCE]},
                    margin_study=margin, n_study=nstudy, motions=motions, fig6_case="c0", machine="test machine",
                    times={}, command="python -m benchmarks.paper_tables")
    again = out.read_text()
    assert "old machine" not in again and again.count(KEEP_MARKER) == 1
    assert again.index("## Steps") < again.index(KEEP_MARKER) < again.index("## Cross-probe\n\nby hand")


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
        if args[0] == "simulate-dataset":  # the manifest the calibration step reads its training sweeps from
            out = Path(args[args.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            (out / "manifest.csv").write_text("case,patient,split,path\n" + "".join(
                f"p{i:04d}_s00,p{i:04d},train,p{i:04d}_s00.igs.mha\n" for i in range(12)))
        if args[0] == "calibrate":
            sweeps = args[1:args.index("--base")]
            assert sweeps == [str(tmp_path / "w" / "data" / "p0000_s00.igs.mha")]
            Path(args[args.index("--out") + 1]).write_text("{}")
        if args[0] in ("train", "evaluate"):
            out = Path(args[args.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            if args[0] == "train":
                (out / "best.safetensors").write_text("")
            else:
                second = "--split" in args
                if second:  # the second test set: every case, a classical row from its fitted estimator.json
                    assert args[args.index("--split") + 1] == "all" and "--method" not in args
                    assert Path(args[args.index("--data") + 1]) == tmp_path / "w" / "data2"
                    model = args[args.index("--model") + 1]
                    if name in ("eval2_linear", "eval2_hybrid"):
                        assert model == str(tmp_path / "w" / "eval" / name[6:] / "estimator.json")
                res = fake_result(name, np.random.default_rng(1 if second else 0))
                (out / "summary.json").write_text(json.dumps(res))
                (out / "cases.json").write_text(json.dumps(res["cases"]))

    monkeypatch.setattr(pt.Steps, "dc2", fake_dc2)
    argv = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "r.md"), "--device", "cpu"]
    assert pt.main(argv) == 0
    first = len(calls)
    # simulate, 4 classical rows (linear, decorrelation, registration, hybrid), train+eval of every
    # learned run, the DC2-Net run's evaluation with registration in-plane, calibrate+eval of the
    # speckle-net; then the second test set's simulation and every Table I row evaluated on it
    n_rows = len(pt.plan(pt.CONFIGS["small"])["table1"])
    assert first == 1 + 4 + 2 * len(pt.plan(pt.CONFIGS["small"])["runs"]) + 1 + 2 + 1 + n_rows
    assert calls.count("simulate_second") == 1 and sum(c.startswith("eval2_") for c in calls) == n_rows
    reg = json.loads((tmp_path / "w" / "calibrated" / "dc2net_n7_m0.25_registered.json").read_text())
    assert reg["kind"] == "registered" and reg["base"].endswith("runs/dc2net_n7_m0.25/best.safetensors")
    report = (tmp_path / "r.md").read_text()
    assert "## Table I" in report and "### Table I over both test sets" in report
    pooled = report.split("### Table I over both test sets")[1].split("\n## ")[0]
    assert "12 test cases pooled from 2 dataset(s) (6 + 6)" in pooled and "| DC2-Net + registration in-plane |" in pooled
    assert pt.main(argv) == 0
    assert len(calls) == first
    # without the second set: no pooled section
    assert pt.main([*argv, "--no-second-test", "--report-only"]) == 0
    assert "over both test sets" not in (tmp_path / "r.md").read_text()


# ---- the notes: a template filled in from the results (benchmarks/notes.py) -----------------------

NOTES_CASES = ("p0000_s00", "p0011_s00", "p0014_s00", "p0018_s00", "p0020_s00")


def notes_result(label, rng, drift=10.0, dice=0.8):
    r = fake_result(label, rng, drift, dice, n=len(NOTES_CASES))
    for c, name in zip(r["cases"], NOTES_CASES):
        c["case"], c["sweep_length_mm"] = name, float(40 + rng.normal(0, 5))
    return r


def notes_results(rng):
    """Every row of the small config's plan, one summary per run as in a real work folder (DC2-Net is
    also Table III's last row and a Fig. 4 point); the render_notes arguments."""
    plan = pt.plan(pt.CONFIGS["small"])
    key = lambda r: r if isinstance(r, str) else r.name  # noqa: E731
    drift = {"linear": 24, "decorrelation": 120}
    by_run = {}
    for r in [*plan["table1"].values(), *plan["ablation"].values(), *plan["margin_study"].values(),
              *plan["n_study"].values()]:
        if key(r) not in by_run:
            by_run[key(r)] = notes_result(key(r), rng, drift.get(key(r), 15 + 5 * rng.random()), 0.85)
    pick = lambda rows: {k: by_run[key(r)] for k, r in rows.items()}  # noqa: E731
    return dict(table1=pick(plan["table1"]), ablation=pick(plan["ablation"]), margin_study=pick(plan["margin_study"]),
                n_study=pick(plan["n_study"]), dataset={"test": 5, "train": 20, "val": 4},
                steps={"train_dc2net_n7_m0.25": {"seconds": 514.6}}, config=pt.CONFIGS["small"])


def test_the_project_notes_render_on_a_synthetic_results_set():
    from pathlib import Path

    from benchmarks.notes import render_notes

    path = Path(pt.__file__).parent / "results_notes_small.md"
    template = path.read_text()
    assert template.count("{") > 60  # its figures are placeholders
    text = render_notes(template, source=str(path), **notes_results(np.random.default_rng(5)))
    assert "{" not in text and "}" not in text
    assert "dc2 simulate-dataset --patients 96 --frames 80 140" in text and "29 cases" in text
    assert "8.6 min on this CPU" in text and "mirror augmentation 0.5," in text


def test_notes_figures_are_the_results_figures():
    from scipy import stats

    from benchmarks.notes import render_notes

    def result(values):
        return {"cases": [{"case": f"c{k}", "drift_rate_percent": v} for k, v in enumerate(values)]}

    lin, dc2 = [20.0, 11.0, 30.0, 25.0], [10.0, 12.0, 14.0, float("nan")]
    table1 = {"Linear Motion": result(lin), pt.REFERENCE: result(dc2)}
    row = "table1[Linear Motion].drift_rate_percent"
    got = render_notes(f"{{table1[DC2-Net].drift_rate_percent:.2f}} ± {{table1[DC2-Net].drift_rate_percent.std:.1f}}, "
                       f"{{{row}.n}} {{{row}.common}} {{{row}.ref_lower}} {{{row}.case[c2]:.0f}} "
                       f"{{{row}.p:.6f}} {{{row}.wilcoxon:.6f}} {{{{literal}}}}", table1=table1)
    p = pr.pvalue_vs(table1["Linear Motion"], table1[pt.REFERENCE], "drift_rate_percent")
    w = stats.wilcoxon(lin[:3], dc2[:3]).pvalue
    assert got == f"12.00 ± 2.0, 4 3 2 30 {p:.6f} {w:.6f} {{literal}}"


@pytest.mark.parametrize("placeholder, message", [
    ("{table1[DC2 Net].drift_rate_percent}", "no table1 row 'DC2 Net'"),
    ("{table1[DC2-Net].drift_rate}", "no case has a value of 'drift_rate'"),
    ("{table1[DC2-Net].drift_rate_percent.median}", "unknown statistic 'median'"),
    ("{table1[DC2-Net].drift_rate_percent.case[p9999_s00]}", "no test case 'p9999_s00'"),
    ("{table1[DC2-Net].drift_rate_percent:.1q}", "format '.1q'"),
    ("{table1[DC2-Net]}", "name a metric"),
    ("{table2[DC2-Net].dice}", "unknown source 'table2'"),
    ("{table1.DC2-Net.dice}", "expected SOURCE[ROW].FIELD"),
    ("{ablation[attention+dropout].dice}", "ablation rows are 'none' or"),
    ("{margin[N=5].dice}", "margin rows are written N=5 M=0.25"),
    ("{margin[N=9 M=0.25].dice}", "no margin row 'N=9 M=0.25'"),
    ("{nstudy[N=4].dice}", "no nstudy row 'N=4'"),
    ("{dataset[holdout]}", "no split 'holdout'"),
    ("{steps[train_x].minutes}", "no step 'train_x'"),
    ("{steps[train_dc2net_n7_m0.25].days}", "takes one of .seconds, .minutes, .hours"),
    ("{config[epoch]}", "no key 'epoch' in config"),
    ("{config[train].mirror}", "no key 'mirror' in config.train"),
    ("{}", "expected SOURCE[ROW].FIELD"),
    ("a lone { brace", "a lone '{'"),
    ("a lone } brace", "a lone '}'"),
])
def test_an_unknown_placeholder_is_an_error(placeholder, message):
    from benchmarks.notes import NotesError, render_notes

    data = notes_results(np.random.default_rng(1))
    with pytest.raises(NotesError, match=re.escape(message)) as e:
        render_notes(f"line one\nthe value {placeholder}.\n", source="notes.md", **data)
    assert str(e.value).startswith("notes.md, line 2: ")


def test_report_only_fills_the_notes_and_refuses_a_bad_one(tmp_path, capsys):
    """`--report-only --notes` end to end on a synthetic work folder: figures filled, or nothing written."""
    import json

    data = notes_results(np.random.default_rng(3))
    work = tmp_path / "w"
    for group in ("table1", "ablation", "margin_study", "n_study"):
        for summary in data[group].values():  # notes_result labels each summary with its run's key
            out = work / "eval" / summary["label"]
            out.mkdir(parents=True, exist_ok=True)
            (out / "summary.json").write_text(json.dumps(summary))
    (work / "data").mkdir()
    (work / "data" / "manifest.csv").write_text("case,patient,split,path\n" + "".join(
        f"c{k},p{k},{s},c{k}.mha\n" for k, s in enumerate(["train"] * 20 + ["val"] * 4 + ["test"] * 5)))
    (work / "steps.json").write_text(json.dumps({"train_dc2net_n7_m0.25": {"seconds": 514.6, "command": "dc2 train"}}))
    notes = tmp_path / "notes.md"
    notes.write_text("DC2-Net: {table1[DC2-Net].drift_rate_percent:.2f} % over {dataset[test]} test cases "
                     "({dataset[all]} in all), {steps[train_dc2net_n7_m0.25].minutes:.1f} min.\n")
    report = tmp_path / "results.md"
    argv = ["--work", str(work), "--out", str(report), "--report-only", "--no-fig7", "--notes", str(notes)]
    assert pt.main(argv) == 0
    mean = np.mean([c["drift_rate_percent"] for c in data["table1"][pt.REFERENCE]["cases"]])
    text = report.read_text()
    assert f"DC2-Net: {mean:.2f} % over 5 test cases (29 in all), 8.6 min." in text
    assert "## Reading these results (written by hand; its figures filled in" in text
    report.unlink()
    notes.write_text("fine line\nDC2-Net: {table1[DC2-Net].drift_rate_percnt:.2f} %\n")
    with pytest.raises(SystemExit, match=r"notes.md, line 2: \{table1\[DC2-Net\].drift_rate_percnt:.2f\}: no case"):
        pt.main(argv)
    assert not report.exists()
    with pytest.raises(SystemExit, match="cannot read --notes .*nope.md"):
        pt.main([*argv[:-1], str(tmp_path / "nope.md")])
    assert not report.exists()
