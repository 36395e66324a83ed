"""Table I's comparison over the test patients of more than one dataset: paired t-tests, pooled.

    python -m benchmarks.pooled_tests --row "LABEL=EVAL_DIR[,EVAL_DIR...]" ... [--focus LABEL ...] [--out X.md]

With 14 test patients, rows with a few very bad sweeps have wide spreads, and a real lead may not
reach p < 0.05. Evaluating every row again on the test patients of a second dataset drawn the same
way (another seed of ``dc2 simulate-dataset``, patients no model was trained on) and pooling the
two sets gives the t-tests more pairs. Each ``--row`` names one method and its ``dc2 evaluate``
folders, one per dataset, in the same order for every row: the k-th folder of every row must hold
the same cases (they are paired by dataset and case name; a row that misses a case is an error).
Writes Table I's metric table over the pooled cases (p-values against the first ``--focus`` row)
and the focus rows against every other row (the mean per-case difference and the two-sided paired
t-test p-value, for the drift rate and the distance error; and on how many cases the focus row has
the lower drift rate).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def pooled_result(dirs: list[Path]) -> dict:
    """One row's evaluations as one result: its cases named ``set<k>:<case>``."""
    from dc2core.errors import DC2Error

    cases = []
    for k, d in enumerate(dirs):
        p = Path(d) / "cases.json"
        try:
            rows = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise DC2Error(f"{d} is not a readable `dc2 evaluate` output folder ({type(e).__name__}: {e})") from None
        cases += [{**r, "case": f"set{k}:{r['case']}"} for r in rows]
    return {"cases": cases}


def parse_row(arg: str) -> tuple[str, list[Path]]:
    """``LABEL=DIR[,DIR...]`` (split at the last ``=``: a label may hold one)."""
    from dc2core.errors import DC2Error

    if "=" not in arg:
        raise DC2Error(f"--row {arg!r}: expected LABEL=EVAL_DIR[,EVAL_DIR...]")
    label, dirs = arg.rsplit("=", 1)
    return label.strip(), [Path(d) for d in dirs.split(",") if d]


def pooled_tables(rows: dict[str, list[Path]], focus: list[str]) -> str:
    from benchmarks.paper_report import metric_table, pvalue_table
    from dc2core.errors import DC2Error

    n_sets = {len(d) for d in rows.values()}
    if len(n_sets) != 1:
        raise DC2Error("every --row needs the same number of evaluation folders (one per dataset)")
    results = {label: pooled_result(d) for label, d in rows.items()}
    names = {label: sorted(c["case"] for c in r["cases"]) for label, r in results.items()}
    first = next(iter(names))
    for label, n in names.items():
        if n != names[first]:
            missing = sorted(set(names[first]) ^ set(n))[:5]
            raise DC2Error(f"row {label!r} and row {first!r} do not hold the same cases (e.g. {', '.join(missing)})")
    bad = [f for f in focus if f not in results]
    if bad:
        raise DC2Error(f"--focus {bad[0]!r} is not a --row label")
    sizes = [sum(c.startswith(f"set{k}:") for c in names[first]) for k in range(len(rows[first]))]
    head = (f"{len(names[first])} test cases pooled from {len(sizes)} dataset(s) ({' + '.join(map(str, sizes))}); "
            "paired two-sided t-tests over them.")
    return "\n".join([head, "", metric_table(results, reference=focus[0] if focus else None), "",
                      pvalue_table(results, focus), "", wins_table(results, focus)]) + "\n"


def wins_table(results: dict, focus: list[str], key: str = "drift_rate_percent") -> str:
    """How many of the cases each focus row has the lower ``key`` on, against every other row."""
    from benchmarks.paper_report import case_values

    lines = ["| Method | against | cases with the lower drift rate |", "|---|---|---|"]
    for f in focus:
        a = case_values(results[f], key)
        for other, r in results.items():
            if other != f:
                b = case_values(r, key)
                common = sorted(set(a) & set(b))
                lines.append(f"| {f} | {other} | {sum(a[c] < b[c] for c in common)} of {len(common)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from dc2core.errors import DC2Error

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--row", nargs="+", required=True, help="LABEL=EVAL_DIR[,EVAL_DIR...], one per method")
    ap.add_argument("--focus", nargs="*", default=None, help="rows tested against every other (default the first)")
    ap.add_argument("--out", help="markdown file to write (default stdout only)")
    args = ap.parse_args(argv)
    try:
        parsed = [parse_row(r) for r in args.row]
        rows = dict(parsed)
        if len(rows) != len(parsed):
            raise DC2Error("two --row arguments have the same label")
        text = pooled_tables(rows, args.focus or [next(iter(rows))])
    except DC2Error as e:
        print(f"pooled_tests: error: {e}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
