"""The hand-written reading of docs/results.md, with its figures filled in from the run's results.

``paper_tables --notes FILE`` reads FILE as a template: prose by hand, every figure a
placeholder that is rendered from the evaluations the report is built from, so that the
figures in the reading cannot go stale when the benchmark reruns. A placeholder is
``{SOURCE[ROW].FIELD...}`` with an optional Python format spec after a colon::

    {table1[DC2-Net].drift_rate_percent:.1f}          mean over the test cases (the table's cell)
    {table1[DC2-Net].drift_rate_percent.std:.1f}      sample standard deviation (ddof = 1)
    {table1[DCL-Net].drift_rate_percent.p:.2g}        paired t-test p against DC2-Net (Table I's last column)
    {table1[Linear Motion].drift_rate_percent.wilcoxon:.2g}   Wilcoxon signed-rank p against DC2-Net
    {table1[Linear Motion].drift_rate_percent.ref_lower}      cases where DC2-Net's value is the lower one
    {table1[Linear Motion].drift_rate_percent.common}         cases both have
    {table1[Linear Motion].drift_rate_percent.n}              cases with a value
    {table1[Linear Motion].sweep_length_mm.case[p0014_s00]:.0f}   one test case's value
    {ablation[attention+corr].dice:.3f}               Table III row by its switches (``none``, or
                                                      ``+``-joined ``attention``, ``corr``, ``margin``)
    {margin[N=5 M=0.25].drift_rate_percent:.1f}       Fig. 4a run
    {nstudy[N=3].drift_rate_percent:.1f}              Fig. 4b run
    {dataset[train]}  {dataset[all]}                  cases per split of the dataset's manifest
    {steps[train_dc2net_n7_m0.25].minutes:.1f}        a step's time (``seconds``, ``minutes``, ``hours``)
    {config[epochs]}  {config[train].mirror_aug}      a value of the benchmark configuration (lists joined
                                                      with spaces: {config[simulate]})

Any metric key of `dc2 evaluate`'s per-case records works (``corr_ax``, ``frame_error_mm``,
...). ``{{`` and ``}}`` are literal braces. Anything else in braces, and every placeholder
that names a row, metric, case or statistic the results do not have, is a :class:`NotesError`
naming the file and the placeholder: the report is not written with a hole in it.
"""
from __future__ import annotations

import re

from benchmarks.paper_report import REFERENCE, case_values

SWITCHES = ("attention", "corr", "margin")  # Table III's (attention, L_corr, L_margin)
_TOKEN = re.compile(r"\{\{|\}\}|\{([^{}]*)\}|[{}]")
_HEAD = re.compile(r"(\w+)\[([^\]]+)\]")
_FIELD = re.compile(r"\.(\w+)(?:\[([^\]]+)\])?")


class NotesError(ValueError):
    """A placeholder of the notes that the results cannot fill."""


def render_notes(template: str, *, source: str = "notes", table1: dict, ablation: dict | None = None,
                 margin_study: dict | None = None, n_study: dict | None = None, dataset: dict | None = None,
                 steps: dict | None = None, config: dict | None = None) -> str:
    """``template`` with every placeholder replaced (see the module docstring).

    Args:
        template: the notes' Markdown.
        source: the notes' file name, for the error messages.
        table1: Table I row label -> evaluation summary (``summary.json`` of `dc2 evaluate`).
        ablation: (attention, L_corr, L_margin) -> summary.
        margin_study: (N, M) -> summary.
        n_study: N -> summary.
        dataset: split -> number of cases.
        steps: step name -> {"seconds": ...} (``steps.json``).
        config: the benchmark configuration (``paper_tables.CONFIGS[name]``).

    Raises:
        NotesError: a placeholder the results cannot fill, or a stray brace.
    """
    ctx = {"table1": table1, "ablation": ablation or {}, "margin": margin_study or {}, "nstudy": n_study or {},
           "dataset": dataset or {}, "steps": steps or {}, "config": config or {}}

    def one(m: re.Match) -> str:
        tok = m.group(0)
        if tok in ("{{", "}}"):
            return tok[0]
        if m.group(1) is None:
            line = template.count("\n", 0, m.start()) + 1
            raise NotesError(f"{source}, line {line}: a lone {tok!r}; write {tok * 2!r} for a literal brace")
        try:
            return _placeholder(m.group(1), ctx)
        except NotesError as e:
            line = template.count("\n", 0, m.start()) + 1
            raise NotesError(f"{source}, line {line}: {{{m.group(1)}}}: {e}") from None

    return _TOKEN.sub(one, template)


def _placeholder(text: str, ctx: dict) -> str:
    head = _HEAD.match(text)
    if head is None:
        raise NotesError("expected SOURCE[ROW].FIELD[:FORMAT], e.g. {table1[DC2-Net].drift_rate_percent:.1f}")
    name, row = head.group(1), head.group(2)
    rest, fmt = text[head.end():], None
    fields = []
    while rest and not rest.startswith(":"):
        f = _FIELD.match(rest)
        if f is None:
            raise NotesError(f"cannot read {rest!r} (expected .FIELD, .FIELD[ARG] or :FORMAT)")
        fields.append((f.group(1), f.group(2)))
        rest = rest[f.end():]
    if rest:
        fmt = rest[1:]
    value = _lookup(name, row, fields, ctx)
    try:
        return format(value, fmt if fmt is not None else (".3g" if isinstance(value, float) else ""))
    except (ValueError, TypeError) as e:
        raise NotesError(f"format {fmt!r} does not apply to {value!r} ({e})") from None


def _lookup(name: str, row: str, fields: list, ctx: dict):
    if name in ("table1", "ablation", "margin", "nstudy"):
        result = _row(name, row, ctx[name])
        if not fields:
            raise NotesError("name a metric, e.g. .drift_rate_percent")
        (key, arg), stat = fields[0], fields[1:]
        if arg is not None:
            raise NotesError(f"a metric takes no [argument], got .{key}[{arg}]")
        if len(stat) > 1:
            raise NotesError(f"one statistic after the metric, got {len(stat)}")
        return _statistic(result, key, stat[0] if stat else ("mean", None), ctx["table1"])
    if name == "dataset":
        counts = ctx["dataset"]
        if fields:
            raise NotesError("dataset[SPLIT] takes no field")
        if not counts:
            raise NotesError("the dataset's manifest.csv was not found")
        if row == "all":
            return sum(counts.values())
        if row not in counts:
            raise NotesError(f"no split {row!r}; the manifest has {', '.join(sorted(counts))}")
        return counts[row]
    if name == "steps":
        times = ctx["steps"]
        if row not in times:
            raise NotesError(f"no step {row!r} in steps.json ({len(times)} steps)")
        units = {"seconds": 1.0, "minutes": 60.0, "hours": 3600.0}
        if len(fields) != 1 or fields[0][0] not in units or fields[0][1] is not None:
            raise NotesError(f"steps[NAME] takes one of .{', .'.join(units)}")
        return float(times[row]["seconds"]) / units[fields[0][0]]
    if name == "config":
        v, path = ctx["config"], "config"
        for key, arg in [(row, None), *fields]:
            if arg is not None or not isinstance(v, dict) or key not in v:
                known = ", ".join(sorted(v)) if isinstance(v, dict) else "none: it is a value"
                raise NotesError(f"no key {key!r}{'[' + arg + ']' if arg else ''} in {path} (known: {known})")
            v, path = v[key], f"{path}.{key}"
        return " ".join(str(x) for x in v) if isinstance(v, (list, tuple)) else v
    raise NotesError(f"unknown source {name!r}; known: table1, ablation, margin, nstudy, dataset, steps, config")


def _row(name: str, row: str, results: dict) -> dict:
    """The evaluation summary of one row, the row named as the notes name it."""
    if name == "table1":
        key = row
    elif name == "ablation":
        on = set() if row == "none" else set(row.split("+"))
        if not on <= set(SWITCHES):
            raise NotesError(f"ablation rows are 'none' or '+'-joined {', '.join(SWITCHES)}; got {row!r}")
        key = tuple(s in on for s in SWITCHES)
    else:
        m = re.fullmatch(r"N=(\d+) M=([0-9.]+)" if name == "margin" else r"N=(\d+)", row)
        if m is None:
            raise NotesError(f"{name} rows are written {'N=5 M=0.25' if name == 'margin' else 'N=5'}; got {row!r}")
        key = (int(m.group(1)), float(m.group(2))) if name == "margin" else int(m.group(1))
    if key not in results:
        raise NotesError(f"no {name} row {row!r} among the evaluated ones ({len(results)} rows)")
    return results[key]


def _statistic(result: dict, key: str, stat: tuple, table1: dict):
    import numpy as np

    vals = case_values(result, key)
    if not vals:
        raise NotesError(f"no case has a value of {key!r}")
    what, arg = stat
    if what == "case":
        if arg not in vals:
            raise NotesError(f"no test case {arg!r} with a value of {key!r}")
        return vals[arg]
    if arg is not None:
        raise NotesError(f"the statistic {what!r} takes no [argument]")
    v = np.array(list(vals.values()))
    if what == "mean":
        return float(v.mean())
    if what == "std":
        return float(v.std(ddof=1)) if v.size > 1 else 0.0
    if what == "n":
        return int(v.size)
    if what not in ("p", "wilcoxon", "ref_lower", "common"):
        raise NotesError(f"unknown statistic {what!r}; known: mean, std, n, p, wilcoxon, ref_lower, common, case[ID]")
    if REFERENCE not in table1:
        raise NotesError(f"the paired statistics compare with {REFERENCE}, which was not evaluated")
    ref = case_values(table1[REFERENCE], key)
    common = sorted(set(vals) & set(ref))
    a, b = np.array([vals[c] for c in common]), np.array([ref[c] for c in common])
    if what == "common":
        return len(common)
    if what == "ref_lower":
        return int((b < a).sum())
    if len(common) < 2 or np.array_equal(a, b):
        raise NotesError(f"{what!r} needs two or more cases where the values differ; {len(common)} in common")
    if what == "p":
        from dc2core.metrics import paired_ttest

        return paired_ttest(a, b).pvalue  # as in Table I's last column
    from scipy import stats

    return float(stats.wilcoxon(a, b).pvalue)  # two-sided, exact for small samples without ties
