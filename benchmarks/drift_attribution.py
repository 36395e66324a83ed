"""Where a motion estimate's drift comes from: each DOF, and each sweep's totals, put right in turn.

    python -m benchmarks.drift_attribution --data DATA --eval [LABEL=]EVAL_DIR ... --out X.md

``EVAL_DIR`` is a folder ``dc2 evaluate`` wrote (``cases.json`` and ``motion/CASE.csv``, the true
and the estimated inter-frame motion of every test sweep); ``DATA`` the dataset it evaluated
(its ``manifest.csv`` names the sweep files, read for their pixel spacing and frame size). For every
sweep the estimate is integrated again as it is, and then with one part replaced by the truth:

- one DOF at a time (``tz``, ``ax``, ``ay``; ``in-plane``: tx, ty, az together; ``out-of-plane``:
  tz, ax, ay together), the DOF's whole series replaced;
- only the sweep's **totals**: the estimated ``ax`` series (``ax total``), or both ``tz`` and
  ``ax`` (``tz + ax totals``), multiplied per sweep by the one factor that makes its sum equal the
  truth's. The shape of the series along the sweep stays the estimate's.

The drift rate (%) of each variant, averaged over the sweeps, tells how much of the drift each part
carries: a column far below the first one is where the estimator loses. A second table gives the
sweeps' **effective lever**, ``sum(tz) / sum(ax in radians)``: how far above the image's origin the
sweep's tilt pivots as a whole (:func:`dc2core.metrics.tilt_lever_mm` is the gap-by-gap slope; the
ratio of the totals is what the final drift sees). An estimator that splits the out-of-plane motion
into translation and tilt from the anatomy alone gives about the same lever for every sweep.

A third table gives the **drivers** of each estimator's tilt-total error: the correlation over
the sweeps of ``log(estimated / true tilt total)`` with the sweep's true lever and tilt size, its
frame count, pixel size and depth, and on simulated sweeps (``dc2 simulate-dataset`` writes each
sweep's settings in ``CASE.json`` beside it) with every numeric setting the simulator drew for it
(``probe.*``: frequency, depth, gain, noise ...; ``sweep.*``: the pivot, the tilt's start and end,
reversals ...), strongest first (``--drivers K``, default 5; 0 leaves the table out). One dataset
per run: for two test sets, run the command once for each.

Nothing is estimated again: the figures come from the evaluation's files, in seconds.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

#: label -> DOF columns (tx, ty, tz, ax, ay, az) replaced by the truth.
REPLACED = {
    "tz": [2],
    "ax": [3],
    "ay": [4],
    "in-plane": [0, 1, 5],
    "out-of-plane": [2, 3, 4],
}
#: label -> DOF columns whose per-sweep sum is set to the truth's (the series scaled).
TOTALS = {
    "ax total": [3],
    "tz + ax totals": [2, 3],
}
COLUMNS = ["as estimated", *REPLACED, *TOTALS]


def read_motion(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(true, estimated) (T-1, 6) motions of one ``motion/CASE.csv`` of ``dc2 evaluate``."""
    from dc2core.errors import FileFormatError

    if not Path(path).is_file():
        raise FileFormatError("no such motion file (was the evaluation interrupted?)", path=path)
    with open(path) as f:
        header = f.readline().strip().split(",")
    want = [f"{w}_{d}" for w in ("true", "pred") for d in ("tx", "ty", "tz", "ax", "ay", "az")]
    if header != want:
        raise FileFormatError(f"expected the columns {','.join(want)}, got {','.join(header)}", path=path)
    try:
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise FileFormatError(f"unreadable motion rows ({e})", path=path) from None
    if a.shape[0] < 2 or a.shape[1] != 12 or not np.isfinite(a).all():
        raise FileFormatError(f"{a.shape[0]} rows of motion (at least 2 finite ones needed)", path=path)
    return a[:, :6], a[:, 6:]


def effective_lever_mm(params) -> float:
    """``sum(tz) / sum(radians(ax))`` of (T-1, 6) motions: the pivot's height above the image's
    origin that the sweep's totals imply (NaN when the tilt sums to under 1 degree)."""
    p = np.asarray(params, dtype=np.float64)
    a = np.radians(p[:, 3]).sum()
    return float(p[:, 2].sum() / a) if abs(a) >= np.radians(1.0) else float("nan")


def variants(true, est) -> dict[str, np.ndarray]:
    """COLUMNS -> the (T-1, 6) motion integrated for that column."""
    out = {"as estimated": est}
    for name, cols in REPLACED.items():
        m = est.copy()
        m[:, cols] = true[:, cols]
        out[name] = m
    for name, cols in TOTALS.items():
        m = est.copy()
        for c in cols:
            s = est[:, c].sum()
            m[:, c] = est[:, c] * (true[:, c].sum() / s) if abs(s) > 1e-12 else est[:, c]
        out[name] = m
    return out


def attribute_case(true, est, *, spacing, frame_shape) -> dict:
    """Drift rate (%) of every column for one sweep, and its true and estimated levers."""
    from dc2core.geometry import integrate
    from dc2core.metrics import trajectory_metrics

    t_poses = integrate(true)
    drift = {k: trajectory_metrics(t_poses, integrate(m), spacing=spacing, frame_shape=frame_shape)["drift_rate_percent"]
             for k, m in variants(true, est).items()}
    ta = true[:, 3].sum()
    return {"drift_rate_percent": drift, "true_std": [float(v) for v in true.std(axis=0)], "tilt_true_deg": float(ta),
            "lever_true_mm": effective_lever_mm(true), "lever_estimated_mm": effective_lever_mm(est),
            "tilt_total_ratio": float(est[:, 3].sum() / ta) if abs(ta) >= 1.0 else float("nan")}


class SweepGeometry:
    """case -> ((sx, sy) mm, (H, W)) of the sweeps of ``data/manifest.csv``, each read once, when
    first asked for."""

    def __init__(self, data: Path):
        from dc2core.io.manifest import read_manifest

        self.data = Path(data)
        self.paths = {row["case"]: self.data / row["path"] for row in read_manifest(self.data)}
        self.cache: dict = {}

    def __call__(self, case: str):
        from dc2core.errors import DC2Error
        from dc2core.io.read import read_sweep

        if case not in self.cache:
            if case not in self.paths:
                raise DC2Error(f"case {case} is not in {self.data / 'manifest.csv'}")
            sw = read_sweep(self.paths[case], masks=None)
            self.cache[case] = (tuple(float(v) for v in sw.spacing), tuple(int(v) for v in sw.frames.shape[1:]))
        return self.cache[case]


def eval_cases(eval_dir: Path) -> list[str]:
    """The case names of a ``dc2 evaluate`` output folder (its ``cases.json``), in its order."""
    from dc2core.errors import DC2Error

    cases_path = eval_dir / "cases.json"
    if not cases_path.is_file():
        raise DC2Error(f"{eval_dir} is not a `dc2 evaluate` output folder (no cases.json)")
    try:
        return [c["case"] for c in json.loads(cases_path.read_text())]
    except (ValueError, TypeError, KeyError) as e:
        raise DC2Error(f"{cases_path}: not the case list `dc2 evaluate` writes ({type(e).__name__}: {e})") from None


def write_outputs(text: str, results: list, out: str | None) -> None:
    """``text`` to ``out`` (markdown) with ``results`` in the .json beside it, when ``out`` is given;
    ``text`` to stdout."""
    if out:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")
        path.write_text(text)
    print(text, end="")


def attribute(eval_dir: Path, geometry: SweepGeometry, label: str | None = None) -> dict:
    """Per-sweep attribution of one evaluation folder, and its means (``label``: the row's name,
    default the evaluation's)."""
    rows = []
    for case in eval_cases(eval_dir):
        true, est = read_motion(eval_dir / "motion" / f"{case}.csv")
        spacing, shape = geometry(case)
        rows.append({"case": case, **attribute_case(true, est, spacing=spacing, frame_shape=shape),
                     "frames": int(len(true) + 1), "pixel_mm": float(spacing[0]),
                     "depth_mm": float(shape[0] * spacing[1])})
    mean = {k: float(np.nanmean([r["drift_rate_percent"][k] for r in rows])) for k in COLUMNS}
    lt = np.array([r["lever_true_mm"] for r in rows])
    le = np.array([r["lever_estimated_mm"] for r in rows])
    ok = np.isfinite(lt) & np.isfinite(le)
    corr = float(np.corrcoef(lt[ok], le[ok])[0, 1]) if ok.sum() >= 3 and np.ptp(le[ok]) > 0 else float("nan")
    return {"label": label or label_of(eval_dir), "cases": rows, "mean_drift_rate_percent": mean,
            "lever_true_mm": value_range(lt), "lever_estimated_mm": value_range(le), "lever_correlation": corr}


def simulation_settings(data: Path, case: str) -> dict[str, float] | None:
    """The numeric settings the simulator drew for one sweep (``CASE.json``'s ``probe`` and ``sweep``,
    as ``probe.NAME`` / ``sweep.NAME``), or None for a sweep without that file (not simulated).
    Each file is read once per process (every estimator row asks for the same sweeps)."""
    out = _read_settings(str(Path(data) / f"{case}.json"))
    return None if out is None else dict(out)


@functools.lru_cache(maxsize=4096)
def _read_settings(path: str) -> dict[str, float] | None:
    path = Path(path)
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except ValueError:
        return None
    out = {}
    for group in ("probe", "sweep"):
        for k, v in ((meta.get(group) or {}) if isinstance(meta, dict) else {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                out[f"{group}.{k}"] = float(v)
    return out or None


def drivers(result: dict, data: Path) -> list[dict] | None:
    """``[{"name", "r", "n"}, ...]``, strongest |r| first: the correlation over the sweeps of
    ``log |estimated / true tilt total|`` with what is known of every sweep: the true lever and the
    size of the true tilt total (``truth.lever_mm``, ``truth.tilt_abs_deg``), its frame count,
    pixel size and image depth (``sweep_file.*``), and on simulated sweeps each simulation setting
    (:func:`simulation_settings`; a setting some sweeps lack is left out). None when fewer than 4
    sweeps have a tilt total to compare."""
    cases = result["cases"]
    ratio = tilt_ratios(result)
    keep = [i for i, q in enumerate(ratio) if np.isfinite(q) and q != 0]
    if len(keep) < 4:
        return None
    y = np.log(np.abs(ratio[keep]))
    table: dict[str, list[float]] = {}
    for i in keep:
        c = cases[i]
        st = {**(simulation_settings(data, c["case"]) or {}), "truth.lever_mm": c["lever_true_mm"],
              "truth.tilt_abs_deg": abs(c["tilt_true_deg"])}
        st.update({f"sweep_file.{k}": c[k] for k in ("frames", "pixel_mm", "depth_mm") if k in c})
        for k, v in st.items():
            table.setdefault(k, []).append(v)
    out = []
    for k, vals in table.items():
        x = np.asarray(vals, dtype=np.float64)
        ok = np.isfinite(x)
        if len(x) != len(y) or ok.sum() < 4 or np.ptp(y[ok]) == 0 \
                or np.ptp(x[ok]) <= 1e-12 * max(1.0, np.abs(x[ok]).max()):
            continue  # a setting the dataset fixed (one probe), or one some sweeps lack
        out.append({"name": k, "r": float(np.corrcoef(x[ok], y[ok])[0, 1]), "n": int(ok.sum())})
    return sorted(out, key=lambda d: -abs(d["r"]))


def value_range(v: np.ndarray) -> list[float]:
    """[min, max] of the finite values (NaN, NaN when there are none: an estimate without tilt)."""
    v = v[np.isfinite(v)]
    return [float(v.min()), float(v.max())] if v.size else [float("nan"), float("nan")]


def fmt(v: float, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.{digits}f}"


def span(r: list[float]) -> str:
    """A [min, max] range as text, "n/a" when there is none (an estimate without tilt)."""
    return "n/a" if not np.isfinite(r).all() else f"{r[0]:.1f} to {r[1]:.1f}"


def tilt_ratios(result: dict) -> np.ndarray:
    """Per-sweep estimated / true tilt totals of one :func:`attribute` result (NaN: under 1 degree)."""
    return np.array([c["tilt_total_ratio"] for c in result["cases"]], dtype=np.float64)


def label_of(eval_dir: Path) -> str:
    """The evaluation's label (its summary.json), or the folder name."""
    try:
        return str(json.loads((eval_dir / "summary.json").read_text())["label"])
    except (OSError, ValueError, KeyError):
        return eval_dir.name


def markdown(results: list[dict], data: Path, n_drivers: int = 5) -> str:
    n = len(results[0]["cases"]) if results else 0
    lines = [f"Drift rate (%, mean over the {n} sweeps of `{data}`) with each part of the estimate replaced "
             "by the truth (`python -m benchmarks.drift_attribution`):", "",
             "| estimator | " + " | ".join(COLUMNS) + " |", "|---|" + "---|" * len(COLUMNS)]
    for r in results:
        lines.append(f"| {r['label']} | " + " | ".join(f"{r['mean_drift_rate_percent'][k]:.1f}" for k in COLUMNS) + " |")
    if results:
        sd = np.mean([c["true_std"] for c in results[0]["cases"]], axis=0)
        units = ("mm",) * 3 + ("deg",) * 3
        signal = ", ".join(f"{n} {v:.3f} {u}" for n, v, u in zip(("tx", "ty", "tz", "ax", "ay", "az"), sd, units))
        lines += ["", "The true inter-frame motion's std over the gaps (mean over the sweeps), the signal each DOF's "
                  f"correlation (Table IV) is about: {signal}."]
    first = results[0]["label"] if results else ""
    lines += ["", "Effective lever of the sweeps (mm above the image's origin, `sum(tz) / sum(ax)`), and the tilt total "
              "(estimated `sum(ax)` over the true one, per sweep; r: its correlation over the sweeps with the "
              f"first estimator's, {first}):", "",
              "| estimator | lever, true: range | lever, estimated: range | lever: r (true, estimated) | "
              "tilt total ratio: mean ± std | tilt total ratio: r with the first |", "|---|---|---|---|---|---|"]
    ref = tilt_ratios(results[0]) if results else None
    for r in results:
        q = tilt_ratios(r)
        ok = np.isfinite(q) & np.isfinite(ref)
        rr = float(np.corrcoef(q[ok], ref[ok])[0, 1]) if ok.sum() >= 3 and np.ptp(q[ok]) > 0 and np.ptp(ref[ok]) > 0 \
            else float("nan")
        fq = q[np.isfinite(q)]
        ratio = f"{fq.mean():.2f} ± {fq.std():.2f}" if fq.size else "n/a"
        lines.append(f"| {r['label']} | {span(r['lever_true_mm'])} | {span(r['lever_estimated_mm'])} | "
                     f"{fmt(r['lever_correlation'])} | {ratio} | {fmt(rr)} |")
    rows = [(r, r.get("drivers")) for r in results]
    if n_drivers > 0 and any(d for _, d in rows):
        lines += ["", "What the tilt-total error follows: r over the sweeps of `log(estimated / true tilt total)` with "
                  "the true lever and tilt, the sweep file's frames, pixel size and depth, and each setting the "
                  f"simulator drew for the sweep (its `CASE.json`, where there is one), the {n_drivers} strongest:", "",
                  "| estimator | sweeps | " +
                  " | ".join(f"{k + 1}." for k in range(n_drivers)) + " |", "|---|---|" + "---|" * n_drivers]
        for r, d in rows:
            if not d:
                continue
            cells = [f"{x['name']} {x['r']:+.2f}" for x in d[:n_drivers]]
            cells += [""] * (n_drivers - len(cells))
            lines.append(f"| {r['label']} | {d[0]['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def attribution_section(data: Path, evals: dict[str, Path]) -> str:
    """The two tables of :func:`markdown` for ``{row label: dc2 evaluate folder}`` (rows whose
    estimate has no motion files, e.g. an evaluation that was not run, are left out)."""
    geometry = SweepGeometry(Path(data))
    results = [attribute(Path(d), geometry, label) for label, d in evals.items() if (Path(d) / "motion").is_dir()]
    for r in results:
        r["drivers"] = drivers(r, Path(data))
    return markdown(results, Path(data)) if results else ""


def label_and_dir(arg: str) -> tuple[str | None, Path]:
    """``LABEL=DIR`` -> (LABEL, DIR), split at the last ``=`` (a label such as "3D CNN (N = 2)" may
    hold one); an existing ``DIR``, whatever its name, -> (None, DIR)."""
    if "=" in arg and not Path(arg).exists():
        label, d = arg.rsplit("=", 1)
        return label, Path(d)
    return None, Path(arg)


def main(argv=None) -> int:
    from dc2core.errors import DC2Error

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="the dataset folder the evaluations ran on (manifest.csv)")
    ap.add_argument("--eval", nargs="+", required=True,
                    help="`dc2 evaluate` output folders, each DIR or LABEL=DIR (default label: the evaluation's)")
    ap.add_argument("--out", help="markdown file to write (the per-sweep figures in a .json beside it); default stdout")
    ap.add_argument("--drivers", type=int, default=5, metavar="K",
                    help="the K simulation settings the tilt-total error follows most (simulated sweeps; default 5, "
                         "0: no table)")
    args = ap.parse_args(argv)
    if args.drivers < 0:
        ap.error(f"--drivers must be >= 0, got {args.drivers}")
    try:
        geometry = SweepGeometry(Path(args.data))
        results = [attribute(d, geometry, label) for label, d in map(label_and_dir, args.eval)]
    except DC2Error as e:
        print(f"drift_attribution: error: {e}", file=sys.stderr)
        return 2
    if args.drivers:
        for r in results:
            r["drivers"] = drivers(r, Path(args.data))
    write_outputs(markdown(results, Path(args.data), args.drivers), results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
