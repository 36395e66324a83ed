"""`make benchmark`: the paper's comparison (Tables I, III, IV; Figs. 4-6) on simulated sweeps.

Steps, each skipped when its output is already there (the run is resumable; delete a step's
folder to redo it):

1. ``dc2 simulate-dataset``: a tracked dataset with train/val/test patients.
2. ``dc2 train --method NAME --config RUN.toml`` for every learned method and every
   (N, M) of the hyper-parameter study, all with the same budget (epochs, preset).
   An interrupted training resumes from its ``last.pt``.
3. ``dc2 evaluate`` of every method (and of the linear / decorrelation baselines) on the test
   patients.
4. A second test set (``second_test``: another seed of the same simulator settings, patients no
   model was trained on; ``--no-second-test`` leaves it out): every Table I row's model (a
   classical row's fitted ``estimator.json``, the same trained or calibrated files) is evaluated
   again on all of its cases (``dc2 evaluate --split all``), and Table I's paired t-tests are
   repeated over both test sets pooled (:mod:`benchmarks.pooled_tests`): 14 test patients leave a
   real lead below significance when a few sweeps are very bad.
5. The report: ``docs/results.md`` and its figures (``docs/results/*.png``).

``--config small`` is sized for a 2-core CPU (a few hours); ``--config paper`` uses the paper's
preset and budget (a GPU). ``--report-only`` rebuilds the report from finished evaluations.
"""
from __future__ import annotations

import argparse
import json
import shlex
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from benchmarks.paper_report import REFERENCE, read_motion_csv, write_report

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

LEARNED_2D = ("cnn2d", "siamese", "multibranch", "convlstm")  # dc2core.models.baseline_nets.BASELINES
ROOT = Path(__file__).resolve().parents[1]
SPECKLE_BASE = ROOT / "dc2core" / "weights" / "speckle_net.json"
#: Table I rows that are not the paper's: the estimators of issue #13, beside the paper's methods
NEW_ROWS = ("Registration (in-plane only)", "DC2-Net + registration in-plane", "Hybrid (fitted on the training split)",
            "Speckle-net (dc2 calibrate, 1 training sweep)")


@dataclass(frozen=True)
class Run:
    """One learned model to train: a method with its N, margin and attention switch."""

    method: str
    n_frames: int
    margin: float = 0.25
    attention: bool | None = None

    @property
    def name(self) -> str:
        att = "" if self.attention is None else ("_att" if self.attention else "_noatt")
        return f"{self.method}_n{self.n_frames}_m{self.margin:g}{att}"

    def toml(self, extra_model: dict, extra_train: dict) -> str:
        model = {"method": self.method, "n_frames": self.n_frames, **extra_model}
        if self.attention is not None:
            model["attention"] = self.attention
        if self.method in LEARNED_2D:
            model["channels_last"] = False  # a 3D memory format; the 2D baselines have rank-4 weights
        train = {"margin": self.margin, **extra_train}
        if self.n_frames - 1 < 2:
            train["val_stride"] = 1  # a window stride above N - 1 would leave gaps without a window
        return f"[model]\n{_toml_table(model)}\n[train]\n{_toml_table(train)}"


@dataclass(frozen=True)
class Calibrated:
    """The bundled speckle-net adapted by ``dc2 calibrate`` to the first ``n_sweeps`` sweeps of
    the training split (the same tracked data the learned methods train on). The command takes
    1-10 sweeps of one frame size and pixel spacing; the simulated datasets draw the imaging depth,
    so the pixel spacing, per patient, and one sweep is what a user calibrating once would give."""

    n_sweeps: int = 1
    epochs: int | None = None  # None: dc2 calibrate's default

    @property
    def name(self) -> str:
        return f"speckle_cal{self.n_sweeps}" + ("" if self.epochs is None else f"_e{self.epochs}")


@dataclass(frozen=True)
class Registered:
    """A trained run's network for the out-of-plane motion, in-plane motion by registration (the
    bundled default's structure, ``{"kind": "registered"}``, on its 320-pixel working grid)."""

    run: Run

    @property
    def name(self) -> str:
        return f"{self.run.name}_registered"


def _toml_table(d: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    return "".join(f"{k} = {val(v)}\n" for k, v in d.items())


#: Configurations. ``simulate`` are the arguments of `dc2 simulate-dataset` (besides --out).
CONFIGS = {
    "small": {
        "preset": "small",
        # One probe model (as in the paper's clinical data; docs/simulator.md says why), 96
        # patients (68 train / 14 val / 14 test). On a 2-core CPU: simulation ~8 min, Table I
        # and III about 1.5 h, the Fig. 4 study (8 more 3D runs) about 1.5 h more.
        "simulate": ["--patients", "96", "--frames", "80", "140", "--height", "240", "--width", "320",
                     "--workers", "2", "--seed", "2023", "--one-probe"],
        # 24 more test patients, the same settings, another seed (simulation ~4 min; every Table I
        # row evaluated on them ~20 min)
        "second_test": ["--patients", "24", "--frames", "80", "140", "--height", "240", "--width", "320",
                        "--workers", "2", "--seed", "4242", "--one-probe"],
        "epochs": 6,
        "model": {},
        "train": {"mirror_aug": 0.5},
        "n_main": 7, "n_dcl": 5, "n_convlstm": 7, "calibration_sweeps": 1,
        "margins": (0.1, 0.25, 1.0),
        "fig4_n": (5, 7),
        "ns": (3, 5, 7),
    },
    "paper": {
        "preset": "paper",
        "simulate": ["--patients", "618", "--frames", "60", "300", "--workers", "16", "--seed", "0"],
        "epochs": 100,
        "model": {},
        "train": {},
        "n_main": 7, "n_dcl": 5, "n_convlstm": 7, "calibration_sweeps": 1,
        "margins": (0.05, 0.1, 0.25, 0.5, 1.0, 2.0),
        "fig4_n": (5, 7),
        "ns": (2, 3, 5, 7, 9, 11),
    },
}


def plan(cfg: dict) -> dict:
    """Label -> Run (learned) or method name (non-learned) of every table row, plus the study runs."""
    n, nd = cfg["n_main"], cfg["n_dcl"]
    table1 = {
        "Linear Motion": "linear",
        "Decorrelation": "decorrelation",
        "2D CNN": Run("cnn2d", 2),
        "Shared Siamese": Run("siamese", 2),
        "Multi-branch": Run("multibranch", 2),
        "3D CNN (N = 2)": Run("cnn3d_n2", 2),
        "ConvLSTM": Run("convlstm", cfg["n_convlstm"]),
        "DCL-Net": Run("dclnet", nd),
        REFERENCE: Run("dc2net", n),
        NEW_ROWS[0]: "registration",
        NEW_ROWS[1]: Registered(Run("dc2net", n)),
        NEW_ROWS[2]: "hybrid",
        NEW_ROWS[3]: Calibrated(cfg.get("calibration_sweeps", 1)),
    }
    ablation = {  # (attention, L_corr, L_margin) -> run (paper Table III)
        (False, False, False): Run("resnext", nd),
        (True, False, False): Run("resnext", nd, attention=True),
        (True, True, False): table1["DCL-Net"],
        (True, True, True): table1[REFERENCE],
    }
    margin_study = {(nn, m): Run("dc2net", nn, m) for nn in cfg["fig4_n"] for m in cfg["margins"]}
    n_study = {nn: Run("dc2net", nn, 0.25) for nn in cfg["ns"]}
    runs = {}
    for r in [*table1.values(), *ablation.values(), *margin_study.values(), *n_study.values()]:
        if isinstance(r, Run):
            runs[r.name] = r
    return {"table1": table1, "ablation": ablation, "margin_study": margin_study, "n_study": n_study, "runs": runs}


# -- running the steps ---------------------------------------------------------------------------

class Steps:
    """Runs `dc2` subcommands, logs them, skips finished ones, and records their times."""

    def __init__(self, work: Path, dry_run: bool = False):
        self.work = work
        self.dry = dry_run
        (work / "logs").mkdir(parents=True, exist_ok=True)
        self.times_path = work / "steps.json"
        self.times = json.loads(self.times_path.read_text()) if self.times_path.exists() else {}
        self.trained: set[str] = set()  # runs trained (or listed, in a dry run) by this invocation

    def dc2(self, name: str, args: list[str]) -> None:
        cmd = [sys.executable, "-m", "dc2core", *args]
        print(f"[benchmark] {name}: {' '.join(args)}", file=sys.stderr, flush=True)
        if self.dry:
            return
        t0 = time.perf_counter()
        with open(self.work / "logs" / f"{name}.log", "a") as log:
            rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
        if rc != 0:
            raise SystemExit(f"[benchmark] step {name} failed (exit {rc}); see {self.work / 'logs' / (name + '.log')}")
        self.times[name] = {"seconds": round(time.perf_counter() - t0, 1), "command": "dc2 " + " ".join(args)}
        self.times_path.write_text(json.dumps(self.times, indent=1))


def simulate(steps: Steps, cfg: dict, *, second: bool = False) -> Path:
    """The dataset (``data/``), or with ``second`` the second test set (``data2/``, ``cfg["second_test"]``)."""
    name, sim = ("data2", cfg["second_test"]) if second else ("data", cfg["simulate"])
    data = steps.work / name
    done = steps.work / f"{name}.DONE"
    if not done.exists():  # the simulator itself keeps the cases already complete
        steps.dc2("simulate_second" if second else "simulate",
                  ["simulate-dataset", "--out", str(data), "--progress-format", "none", *sim])
        if not steps.dry:
            done.write_text("ok\n")
    return data


def train(steps: Steps, cfg: dict, data: Path, run: Run, device: str) -> Path:
    out = steps.work / "runs" / run.name
    done = out / "DONE"
    if done.exists() or run.name in steps.trained:
        return out / "best.safetensors"
    steps.trained.add(run.name)
    toml = steps.work / "configs" / f"{run.name}.toml"
    toml.parent.mkdir(parents=True, exist_ok=True)
    toml.write_text(run.toml(cfg["model"], cfg["train"]))
    common = ["--progress-format", "none", "--device", device, "--epochs", str(cfg["epochs"])]
    if (out / "last.pt").exists():
        steps.dc2(f"train_{run.name}", ["train", "--data", str(data), "--out", str(out), "--resume", *common])
    else:
        if out.exists():
            shutil.rmtree(out)
        steps.dc2(f"train_{run.name}", ["train", "--data", str(data), "--out", str(out), "--preset", cfg["preset"],
                                        "--config", str(toml), "--method", run.method, *common])
    if not steps.dry:
        done.write_text("ok\n")
    return out / "best.safetensors"


def calibrate(steps: Steps, data: Path, c: Calibrated) -> Path:
    """``dc2 calibrate`` of the bundled speckle-net on the first ``c.n_sweeps`` training sweeps."""
    out = steps.work / "calibrated" / f"{c.name}.json"
    if (steps.work / "calibrated" / f"{c.name}.DONE").exists():
        return out
    paths = []
    if not steps.dry:
        from dc2core.io.manifest import read_manifest

        paths = [r["path"] for r in read_manifest(data) if r["split"] == "train"][:c.n_sweeps]
    out.parent.mkdir(parents=True, exist_ok=True)
    extra = [] if c.epochs is None else ["--epochs", str(c.epochs)]
    steps.dc2(f"calibrate_{c.name}", ["calibrate", *paths, "--base", str(SPECKLE_BASE), "--out", str(out),
                                      "--overwrite", "--progress-format", "none", *extra])
    if not steps.dry:
        (steps.work / "calibrated" / f"{c.name}.DONE").write_text("ok\n")
    return out


def source_of(steps: Steps, cfg: dict, data: Path, r, device: str) -> list[str]:
    """`dc2 evaluate`'s estimator arguments of a table row (training or calibrating it first)."""
    if isinstance(r, str):  # Table I's sweeps vary in depth, so in pixel spacing: the hybrid row is fitted across them
        return ["--method", r, *(["--allow-mixed-settings"] if r == "hybrid" else [])]
    if isinstance(r, Calibrated):
        return ["--model", str(calibrate(steps, data, r))]
    if isinstance(r, Registered):
        net = train(steps, cfg, data, r.run, device)
        out = steps.work / "calibrated" / f"{r.name}.json"
        if not steps.dry:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({"kind": "registered", "base": str(net.resolve()),
                                       "registration": {"max_side": 320}}, indent=2) + "\n")
        return ["--model", str(out)]
    return ["--model", str(train(steps, cfg, data, r, device))]


def evaluate(steps: Steps, data: Path, key: str, source: list[str], device: str, *, second: bool = False) -> Path:
    """``dc2 evaluate`` of one row on the test split (``eval/KEY``), or with ``second`` on every
    case of the second test set (``eval2/KEY``)."""
    out = steps.work / ("eval2" if second else "eval") / key
    if not (out / "summary.json").exists():
        steps.dc2(f"eval{'2' if second else ''}_{key}",
                  ["evaluate", *source, "--data", str(data), "--out", str(out), "--overwrite", "--label", key,
                   "--device", device, "--progress-format", "none", *(["--split", "all"] if second else [])])
    return out


def second_source(steps: Steps, cfg: dict, data: Path, r, device: str) -> list[str]:
    """The estimator arguments of a row on the second test set: the main evaluation's models (a
    classical row's ``estimator.json``, fitted on the training split; the same network files)."""
    if isinstance(r, str):
        return ["--model", str(steps.work / "eval" / r / "estimator.json")]
    return source_of(steps, cfg, data, r, device)


def pooled_section(work: Path, table1: dict, rows: dict, focus: list[str]) -> str | None:
    """Table I's paired t-tests over the test split and the second test set pooled (rows of
    ``table1`` evaluated on both), or None where no row has both."""
    from benchmarks.pooled_tests import pooled_tables

    key = lambda r: r if isinstance(r, str) else r.name  # noqa: E731
    both = {lab: [work / "eval" / key(rows[lab]), work / "eval2" / key(rows[lab])] for lab in table1
            if (work / "eval2" / key(rows[lab]) / "cases.json").exists() and (work / "eval" / key(rows[lab]) / "cases.json").exists()}
    focus = [f for f in focus if f in both]
    if len(both) < 2 or not focus:
        return None
    return pooled_tables(both, focus)


def _load(eval_dir: Path) -> dict | None:
    p = eval_dir / "summary.json"
    return json.loads(p.read_text()) if p.exists() else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=sorted(CONFIGS), default="small")
    ap.add_argument("--out", default="docs/results.md", help="the report (figures go beside it)")
    ap.add_argument("--work", default=None, help="working folder (default benchmark-work/CONFIG)")
    ap.add_argument("--device", default="auto", help="device for training and evaluation")
    ap.add_argument("--only", nargs="*", default=None, help="train/evaluate only these table rows (labels)")
    ap.add_argument("--no-study", action="store_true", help="skip the Fig. 4 hyper-parameter study")
    ap.add_argument("--study", choices=("all", "frames", "margin"), default="all",
                    help="which half of the Fig. 4 study to run: drift vs N, vs M, or both (default)")
    ap.add_argument("--notes", default=None,
                    help="a Markdown file appended as the report's hand-written reading; its "
                         "{table1[DC2-Net].drift_rate_percent:.1f}-like placeholders are filled in (benchmarks/notes.py)")
    ap.add_argument("--report-only", action="store_true", help="only rebuild the report from finished evaluations")
    ap.add_argument("--dry-run", action="store_true", help="print the steps that would run")
    ap.add_argument("--simulate-args", default=None,
                    help="arguments of `dc2 simulate-dataset` replacing the config's (one quoted string)")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs replacing the config's")
    ap.add_argument("--fig7-cases", type=int, default=2, help="test cases rendered for Fig. 7 (default 2)")
    ap.add_argument("--no-fig7", action="store_true", help="skip the Fig. 7 renderings")
    ap.add_argument("--no-second-test", action="store_true",
                    help="skip the second test set (Table I's rows again on the patients of another seed, pooled)")
    args = ap.parse_args(argv)
    cfg = dict(CONFIGS[args.config])
    if args.simulate_args is not None:
        cfg["simulate"] = shlex.split(args.simulate_args)
    if args.epochs is not None:
        cfg["epochs"] = args.epochs
    work = Path(args.work or f"benchmark-work/{args.config}")
    steps = Steps(work, dry_run=args.dry_run)
    p = plan(cfg)
    device = args.device
    if device == "auto":
        try:
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        except ImportError:
            device = "cpu"
    rows = {k: v for k, v in p["table1"].items() if args.only is None or k in args.only}
    study = {}
    if not args.no_study:
        if args.study in ("all", "margin"):
            study.update({r.name: r for r in p["margin_study"].values()})
        if args.study in ("all", "frames"):
            study.update({r.name: r for r in p["n_study"].values()})
    ablation_runs = {r.name: r for r in p["ablation"].values()}
    if not args.report_only:
        data = simulate(steps, cfg)
        todo = list(rows.values()) + (list({**ablation_runs, **study}.values()) if args.only is None else [])
        seen = set()
        for r in todo:
            k = r if isinstance(r, str) else r.name
            if k in seen:
                continue
            seen.add(k)
            evaluate(steps, data, k, source_of(steps, cfg, data, r, device), device)
        if cfg.get("second_test") and not args.no_second_test and rows:
            data2 = simulate(steps, cfg, second=True)
            for r in {(r if isinstance(r, str) else r.name): r for r in rows.values()}.values():
                k = r if isinstance(r, str) else r.name
                evaluate(steps, data2, k, second_source(steps, cfg, data, r, device), device, second=True)
    if args.dry_run:
        return 0
    key = lambda r: r if isinstance(r, str) else r.name  # noqa: E731
    ev = lambda r: _load(work / "eval" / key(r))  # noqa: E731
    table1 = {lab: ev(r) for lab, r in p["table1"].items() if ev(r) is not None}
    ablation = {sw: ev(r) for sw, r in p["ablation"].items() if ev(r) is not None}
    margin = {} if args.no_study else {k: ev(r) for k, r in p["margin_study"].items() if ev(r) is not None}
    nstudy = {} if args.no_study else {k: ev(r) for k, r in p["n_study"].items() if ev(r) is not None}
    motions, case = {}, None
    if REFERENCE in table1 and table1[REFERENCE].get("cases", []):
        case = table1[REFERENCE].get("cases", [])[0]["case"]
        for lab in ("DCL-Net", REFERENCE):
            f = work / "eval" / key(p["table1"][lab]) / "motion" / f"{case}.csv"
            if f.exists():
                motions[lab] = read_motion_csv(f)
    ds, counts = None, {}
    man = work / "data" / "manifest.csv"
    if man.exists():
        import csv

        with open(man, newline="") as fh:
            splits = [r["split"] for r in csv.DictReader(fh)]
        counts = {s: splits.count(s) for s in sorted(set(splits))}
        ds = {s: f"{n} case{'s' if n != 1 else ''}" for s, n in counts.items()}
    notes = None
    if args.notes:  # rendered before anything is written: a placeholder the results cannot fill stops here
        from benchmarks.notes import NotesError, render_notes

        try:
            notes = render_notes(Path(args.notes).read_text(), source=args.notes, table1=table1, ablation=ablation,
                                 margin_study=margin, n_study=nstudy, dataset=counts, steps=steps.times, config=cfg)
        except OSError as e:
            raise SystemExit(f"[benchmark] cannot read --notes {args.notes}: {e.strerror or e}") from None
        except NotesError as e:
            raise SystemExit(f"[benchmark] {e}") from None
    fig7 = []
    fig7_evals = {lab: work / "eval" / key(p["table1"][lab]) for lab in ("DCL-Net", REFERENCE) if lab in table1}
    if len(fig7_evals) == 2 and (work / "data" / "manifest.csv").exists() and not args.no_fig7:
        from benchmarks.fig7 import plot_fig7

        cases = [c["case"] for c in table1[REFERENCE].get("cases", [])[:args.fig7_cases]]
        try:
            fig7 = plot_fig7(work / "data", fig7_evals, cases, Path(args.out).parent / Path(args.out).stem)
        except Exception as e:  # noqa: BLE001 - a picture must not cost the tables (no EGL, a huge grid)
            print(f"[benchmark] Fig. 7 left out: {type(e).__name__}: {e}", file=sys.stderr)
            fig7 = []
    attribution = None
    if table1 and man.exists():
        from benchmarks.drift_attribution import attribution_section
        from dc2core.errors import DC2Error

        try:
            attribution = attribution_section(work / "data", {lab: work / "eval" / key(p["table1"][lab]) for lab in table1})
        except DC2Error as e:  # a missing or foreign motion file must not cost the tables
            print(f"[benchmark] the drift attribution left out: {e}", file=sys.stderr)
    pooled = None
    if table1 and not args.no_second_test:
        from dc2core.errors import DC2Error

        try:
            pooled = pooled_section(work, table1, p["table1"], [k for k in (NEW_ROWS[1], REFERENCE) if k in table1])
        except DC2Error as e:  # rows evaluated on different cases must not cost the tables
            print(f"[benchmark] the pooled tests left out: {e}", file=sys.stderr)
    from benchmarks.run import machine

    write_report(Path(args.out), config_name=args.config, table1=table1, ablation=ablation, margin_study=margin,
                 n_study=nstudy, motions=motions, fig6_case=case, machine=machine(), times=steps.times,
                 command="python -m benchmarks.paper_tables " + shlex.join(sys.argv[1:] if argv is None else argv),
                 dataset=ds, notes=notes, fig7=fig7, new_rows=NEW_ROWS, attribution=attribution, pooled=pooled)
    print(f"[benchmark] wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
