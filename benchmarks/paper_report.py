"""The report of `make benchmark`: Tables I, III, IV and Figs. 4-6 from evaluation summaries.

Pure formatting of the ``summary.json`` files that ``dc2 evaluate`` writes (label -> summary dict
with its per-case rows); unit-tested on fake inputs (tests/test_paper_tables.py). The steps that
produce those files are in :mod:`benchmarks.paper_tables`; the notes templating in
:mod:`benchmarks.notes` reads the same per-case values (:func:`case_values`).
"""
from __future__ import annotations

import datetime
from pathlib import Path

#: Metrics of Table I: key, column title, True when lower is better.
TABLE1_METRICS = [
    ("distance_error_mm", "Distance Error (mm)", True),
    ("frame_error_mm", "Frame Error (mm)", True),
    ("final_drift_mm", "Final Drift (mm)", True),
    ("drift_rate_percent", "Drift Rate (%)", True),
    ("dice", "Prostate Dice", False),
    ("volume_error_cc", "Prostate Error (cc)", True),
]
DOF = ("tx", "ty", "tz", "ax", "ay", "az")
DOF_TITLES = ("tX", "tY", "tZ", "αX", "αY", "αZ")
REFERENCE = "DC2-Net"

# -- the report (pure formatting of evaluation results; unit-tested on fake inputs) ------------

def _cases(result: dict) -> list[dict]:
    return result.get("cases", [])


def case_values(result: dict, key: str) -> dict:
    """case -> finite value of one metric."""
    import math

    out = {}
    for r in _cases(result):
        v = r.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[r["case"]] = float(v)
    return out


def mean_std(values) -> tuple[float, float, int]:
    import numpy as np

    v = np.asarray(list(values), dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def _fmt(m: float, s: float, digits: int) -> str:
    import math

    return "n/a" if math.isnan(m) else f"{m:.{digits}f}±{s:.{digits}f}"


def pvalue_vs(result: dict, ref: dict, key: str) -> float:
    """Paired t-test p-value of a method vs the reference, over the cases both have."""
    from dc2core.metrics import paired_ttest

    a, b = case_values(result, key), case_values(ref, key)
    common = sorted(set(a) & set(b))
    return paired_ttest([a[c] for c in common], [b[c] for c in common]).pvalue


def metric_table(results: dict, metrics=TABLE1_METRICS, *, reference: str | None = REFERENCE,
                 row_titles: dict | None = None, pvalues: bool = True) -> str:
    """Markdown table: rows = methods (dict order), columns = metrics as mean±std, best mean in bold.

    Args:
        results: label -> evaluation summary (``summary.json`` of `dc2 evaluate`, with "cases").
        metrics: (key, title, lower_is_better) columns; a column no method has is left out.
        reference: label of the method the others are t-tested against (p-values in a last column).
        row_titles: optional label -> text of the first column.
    """
    import math

    cols = [m for m in metrics if any(case_values(r, m[0]) for r in results.values())]
    stats = {lab: {k: mean_std(case_values(r, k).values()) for k, _, _ in cols} for lab, r in results.items()}
    best = {}
    for k, _, lower in cols:
        means = [s[k][0] for s in stats.values() if not math.isnan(s[k][0])]
        best[k] = (min(means) if lower else max(means)) if means else None
    with_p = pvalues and reference in results
    head = ["Method"] + [t for _, t, _ in cols] + ([f"p vs {reference} (paired t-test)"] if with_p else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for lab, r in results.items():
        cells = [(row_titles or {}).get(lab, lab)]
        for k, _, _ in cols:
            m, s, _ = stats[lab][k]
            digits = 2 if k != "dice" else 3
            txt = _fmt(m, s, digits)
            cells.append(f"**{txt}**" if best[k] is not None and m == best[k] else txt)
        if with_p:
            if lab == reference:
                cells.append("—")
            else:
                ps = []
                for k, t, _ in cols:
                    p = pvalue_vs(r, results[reference], k)
                    if not math.isnan(p):
                        ps.append(f"{t.split(' (')[0]}: {p:.2g}")
                cells.append("; ".join(ps) or "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pvalue_table(results: dict, focus: list, metrics=(("drift_rate_percent", "Drift Rate (%)"),
                                                   ("distance_error_mm", "Distance Error (mm)"))) -> str:
    """Markdown table: each ``focus`` row of ``results`` against every other row, the paired
    t-test p-value per metric and the mean difference (focus minus other; negative: focus lower)."""
    import math

    head = ["Method", "against"] + [f"{t}: difference, p" for _, t in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for f in focus:
        if f not in results:
            continue
        for other, r in results.items():
            if other == f:
                continue
            cells = [f, other]
            for k, _ in metrics:
                a, b = case_values(results[f], k), case_values(r, k)
                common = sorted(set(a) & set(b))
                diff = sum(a[c] - b[c] for c in common) / len(common) if common else math.nan
                p = pvalue_vs(results[f], r, k)
                cells.append("n/a" if math.isnan(diff) else f"{diff:+.2f}, {p:.2g}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_table(results_by_switches: dict) -> str:
    """Paper Table III: rows keyed by (attention, L_corr, L_margin)."""
    tick = lambda b: "✓" if b else ""  # noqa: E731
    res = {" | ".join([tick(a), tick(c), tick(m)]): r for (a, c, m), r in results_by_switches.items()}
    table = metric_table(res, TABLE1_METRICS[:5], reference=None, pvalues=False)
    lines = table.split("\n")
    lines[0] = lines[0].replace("| Method |", "| Attention | L_corr | L_margin |", 1)
    lines[1] = "|---|---" + lines[1]
    return "\n".join(lines)


def correlation_table(results: dict) -> str:
    """Paper Table IV: per-DOF Pearson correlation (mean±std over test cases) per method."""
    import numpy as np

    labs = list(results)
    lines = ["| DOF | " + " | ".join(labs) + " |", "|" + "---|" * (len(labs) + 1)]
    for d, title in zip(DOF, DOF_TITLES):
        cells = [_fmt(*mean_std(case_values(results[lab], f"corr_{d}").values())[:2], 2) for lab in labs]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    mean_cells = []
    for lab in labs:
        per_case = [np.nanmean([r.get(f"corr_{d}", np.nan) for d in DOF]) for r in _cases(results[lab])]
        mean_cells.append(_fmt(*mean_std(per_case)[:2], 2))
    lines.append("| Mean | " + " | ".join(mean_cells) + " |")
    return "\n".join(lines)


def plot_fig4(margin_results: dict, n_results: dict, path: Path, *, baseline: float | None = None) -> Path:
    """Fig. 4: drift rate vs margin M (one line per N) and vs N (M = 0.25); error bars = std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for n in sorted({k[0] for k in margin_results}):
        ms = sorted(m for (nn, m) in margin_results if nn == n)
        st = [mean_std(case_values(margin_results[(n, m)], "drift_rate_percent").values()) for m in ms]
        a.errorbar(ms, [s[0] for s in st], yerr=[s[1] for s in st], marker="o", capsize=3, label=f"DC2-Net, N = {n}")
    if baseline is not None:
        a.axhline(baseline, color="k", lw=1, label="DCL-Net")
    a.set_xscale("log")
    a.set_xlabel("margin M")
    a.set_ylabel("drift rate (%)")
    a.legend()
    ns = sorted(n_results)
    st = [mean_std(case_values(n_results[n], "drift_rate_percent").values()) for n in ns]
    b.errorbar(ns, [s[0] for s in st], yerr=[s[1] for s in st], marker="o", capsize=3, color="g")
    b.set_xlabel("frames per segment N (M = 0.25)")
    b.set_ylabel("drift rate (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_fig5(results: dict, path: Path) -> Path:
    """Fig. 5: per test case, mean true vs mean predicted motion of each DOF (one colour per method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(11, 7))
    for ax, d, title in zip(axes.ravel(), DOF, DOF_TITLES):
        lo, hi = float("inf"), float("-inf")
        for lab, r in results.items():
            x = [c[f"true_mean_{d}"] for c in _cases(r) if f"true_mean_{d}" in c]
            y = [c[f"pred_mean_{d}"] for c in _cases(r) if f"pred_mean_{d}" in c]
            ax.scatter(x, y, s=12, label=lab)
            if x:
                lo, hi = min(lo, *x, *y), max(hi, *x, *y)
        if lo < hi:
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_title(title + (" (mm)" if d.startswith("t") else " (deg)"))
        ax.set_xlabel("ground truth")
        ax.set_ylabel("prediction")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_fig6(motions: dict, path: Path, case: str) -> Path:
    """Fig. 6: the 6 DOF along one case; ``motions`` = label -> (T-1, 12) [true 6 | pred 6]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(6, 1, figsize=(9, 11), sharex=True)
    first = next(iter(motions.values()))
    for k, (ax, title) in enumerate(zip(axes, DOF_TITLES)):
        ax.plot(first[:, k], "k-", lw=1.2, label="ground truth")
        for lab, m in motions.items():
            ax.plot(m[:, 6 + k], lw=1, label=lab)
        ax.set_ylabel(title + (" (mm)" if k < 3 else " (deg)"))
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("frame gap")
    fig.suptitle(f"inter-frame motion along test case {case}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def read_motion_csv(path) -> "object":
    import numpy as np

    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def write_report(out: Path, *, config_name: str, table1: dict, ablation: dict, margin_study: dict,
                 n_study: dict, motions: dict | None, fig6_case: str | None, machine: str, times: dict,
                 command: str, dataset: dict | None = None, notes: str | None = None,
                 fig7: list | None = None, new_rows=None, attribution: str | None = None,
                 pooled: str | None = None) -> Path:
    """docs/results.md and docs/results/*.png from evaluation summaries (label -> summary.json dict)."""
    figdir = out.parent / out.stem
    figdir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    total = sum(t.get("seconds", 0) for t in times.values())
    n_test = max((len(_cases(r)) for r in table1.values()), default=0)
    parts = [
        "# Results: the paper's comparison on simulated sweeps", "",
        f"Written by `{command}` on {stamp} (config `{config_name}`).", "",
        f"Machine: {machine}. Total step time: {total / 3600:.2f} h (per step in the table at the end).", "",
        "These are **simulated** tracked sweeps (`dc2 simulate-dataset`), not the paper's clinical "
        "data: compare methods with each other, not with the paper's numbers. Every learned method "
        f"was trained with the same budget; test cases: {n_test}; metrics defined in "
        "[evaluation.md](evaluation.md).", "",
    ]
    if dataset:
        parts += ["Dataset: " + ", ".join(f"{k} {v}" for k, v in dataset.items()) + ".", ""]
    learned = {k: v for k, v in table1.items() if k not in ("Linear Motion", "Decorrelation")}
    parts += ["## Table I: comparison of methods", "",
              "Mean±std over the test cases; best mean in bold; last column: two-sided paired t-test "
              f"p-values against {REFERENCE} per metric.", "", metric_table(table1), ""]
    focus = [k for k in (new_rows or ()) if k in table1]
    if focus:
        parts += ["### The estimators of issue #13 against every row", "",
                  "Mean per-case difference (this row minus the other; negative: lower) and two-sided paired "
                  "t-test p-value over the test cases.", "", pvalue_table(table1, focus), ""]
    if pooled:
        parts += ["### Table I over both test sets", "",
                  "Every row's model evaluated again on the second test set (patients of another seed, the same "
                  "simulator settings; no model saw them), the two sets pooled (`benchmarks.pooled_tests`): "
                  "the metrics, the paired t-tests, and on how many cases each focus row has the lower drift rate.",
                  "", pooled.strip(), ""]
    if ablation:
        parts += ["## Table III: ablation", "", ablation_table(ablation), ""]
    if learned:
        parts += ["## Table IV: per-DOF correlation", "",
                  "Pearson correlation over the frames of each test case between the true and predicted "
                  "inter-frame motion, mean±std over cases.", "", correlation_table(learned), ""]
    if attribution:
        parts += ["## Where the drift comes from", "",
                  "Each row's estimate integrated again with one part of it replaced by the truth "
                  "(`benchmarks.drift_attribution`; docs/evaluation.md, \"Where the drift comes from\").", "",
                  attribution.strip(), ""]
    if margin_study or n_study:
        base = None
        if "DCL-Net" in table1:
            base = mean_std(case_values(table1["DCL-Net"], "drift_rate_percent").values())[0]
        plot_fig4(margin_study, n_study, figdir / "fig4_margin_frames.png", baseline=base)
        parts += ["## Fig. 4: drift rate vs margin M and frames N", "",
                  f"![Fig. 4]({figdir.name}/fig4_margin_frames.png)", ""]
    fig5 = {k: table1[k] for k in ("DCL-Net", REFERENCE) if k in table1}
    if fig5:
        plot_fig5(fig5, figdir / "fig5_correlation.png")
        parts += ["## Fig. 5: mean motion per test case, truth vs prediction", "",
                  f"![Fig. 5]({figdir.name}/fig5_correlation.png)", ""]
    if motions:
        plot_fig6(motions, figdir / "fig6_motion.png", fig6_case or "")
        parts += ["## Fig. 6: motion along one test case", "", f"![Fig. 6]({figdir.name}/fig6_motion.png)", ""]
    if fig7:
        parts += ["## Fig. 7: reconstructions of test sweeps", "",
                  "Each row: the sweep compounded with the tracked trajectory, then with the trajectories "
                  "DCL-Net and DC2-Net estimated (anchored at the first tracked pose), on one grid; grey: "
                  "three orthogonal slices, red: the simulator's prostate masks posed with that trajectory.", ""]
        parts += [f"![Fig. 7, {Path(f).stem}]({figdir.name}/{Path(f).name})" for f in fig7] + [""]
    if notes:
        parts += ["## Reading these results (written by hand; its figures filled in from the results above)", "",
                  notes.strip(), ""]
    parts += ["## Steps", "", "| step | seconds | command |", "|---|---|---|"]
    parts += [f"| {k} | {v.get('seconds', '')} | `{v.get('command', '')}` |" for k, v in times.items()]
    kept = kept_sections(out)
    parts += ["", KEEP_MARKER, "", kept.strip(), ""] if kept.strip() else []
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts) + "\n")
    return out


#: The line of docs/results.md after which the sections written by hand (the estimators of later
#: issues, each with its own command) are kept when this page is written again.
KEEP_MARKER = ("<!-- Everything below this line was written by hand or by other commands (each section "
               "names its own); benchmarks.paper_tables keeps it when it rewrites this page. -->")


def kept_sections(out: Path) -> str:
    """The text after :data:`KEEP_MARKER` of an existing page (empty when there is none)."""
    try:
        text = Path(out).read_text()
    except OSError:
        return ""
    head, sep, tail = text.partition(KEEP_MARKER)
    return tail if sep else ""


# -- main ----------------------------------------------------------------------------------------
