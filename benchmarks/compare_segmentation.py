"""Two segmentation models on the same sweeps: `python -m benchmarks.compare_segmentation`.

Each ``--pair BASE.json CANDIDATE.json`` is one set of sweeps scored twice by
``benchmarks.segmentation_families --json`` (the bundled model and ``--model M``, the same
``--data`` / ``--seed``). Records are paired by (family, case). Per pair and pooled over the pairs
marked ``--pool`` (e.g. the shallow-depth sets): mean 3D Dice of each, how many sweeps the
candidate scores higher / lower, the paired Wilcoxon p; and over all pairs the counts a shipping
rule looks at (docs/segmentation.md, "A field cut"): sweeps below 0.7 and those of them with no
trust reason, good sweeps with a segmentation reason, and coverage false alarms (a coverage reason
on a sweep that imaged >= 95 % of the gland while its true outlines give none).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

LOW_DICE = 0.7
IMAGED = 0.95


def _records(path) -> dict:
    recs = json.loads(Path(path).read_text())["records"]
    return {(r["family"], r["case"]): r for r in recs}


def paired(base_path, cand_path) -> list[tuple[dict, dict]]:
    """(base, candidate) records of the same sweeps; refuses files that do not hold the same ones."""
    a, b = _records(base_path), _records(cand_path)
    if set(a) != set(b):
        raise SystemExit(f"{base_path} and {cand_path} do not hold the same sweeps "
                         f"({len(set(a) ^ set(b))} differ): score one --data with both models")
    return [(a[k], b[k]) for k in sorted(a)]


def dice_row(name: str, pairs) -> dict:
    from scipy.stats import wilcoxon

    da = np.array([a["dice"] for a, _ in pairs])
    db = np.array([b["dice"] for _, b in pairs])
    p = float(wilcoxon(db, da).pvalue) if np.any(db != da) else 1.0
    return {"set": name, "n": len(pairs), "base": float(da.mean()), "candidate": float(db.mean()),
            "higher": int((db > da).sum()), "lower": int((db < da).sum()), "p": p}


def counts(records) -> dict:
    """The rule's counts for one model's records."""
    from dc2core.trust import coverage_reasons

    low = [r for r in records if r["dice"] < LOW_DICE]
    flagged = [r for r in low if r["seg_reason"] or r["coverage_reason"] or r["volume_reason"]]
    good_seg = sum(1 for r in records if r["dice"] >= LOW_DICE and r["seg_reason"])
    false_alarms = sum(1 for r in records if r["coverage_reason"] and r["volume_true_cc"] / r["phantom_cc"] >= IMAGED
                       and not coverage_reasons(r["true_coverage"]))
    return {"below_0.7": len(low), "below_0.7_without_reason": len(low) - len(flagged),
            "good_with_segmentation_reason": good_seg, "coverage_false_alarms": false_alarms}


def report(pairs_by_set: dict, pool: list[str]) -> str:
    rows = [dice_row(name, pairs) for name, pairs in pairs_by_set.items()]
    if pool:
        rows.append(dice_row(" + ".join(pool), [p for name in pool for p in pairs_by_set[name]]))
    allp = [p for pairs in pairs_by_set.values() for p in pairs]
    ca, cb = counts([a for a, _ in allp]), counts([b for _, b in allp])
    lines = ["| sweeps | n | base | candidate | higher / lower | p |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['set']} | {r['n']} | {r['base']:.3f} | {r['candidate']:.3f} | {r['higher']} / {r['lower']} | "
              f"{r['p']:.2g} |" for r in rows]
    lines += ["", f"| over the {len(allp)} sweeps | base | candidate |", "|---|---|---|"]
    lines += [f"| {k.replace('_', ' ')} | {ca[k]} | {cb[k]} |" for k in ca]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair", nargs=3, action="append", required=True, metavar=("NAME", "BASE.json", "CANDIDATE.json"),
                    help="one set of sweeps scored by both models (repeat)")
    ap.add_argument("--pool", nargs="*", default=[], metavar="NAME", help="sets also pooled in one row")
    args = ap.parse_args(argv)
    sets = {name: paired(a, b) for name, a, b in args.pair}
    unknown = [n for n in args.pool if n not in sets]
    if unknown:
        ap.error(f"--pool names no --pair: {unknown}")
    print(report(sets, args.pool), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
