"""Every numeric (and device) option of every `dc2` command: a bad value gives one line naming
the option and its rule, exit status 2, and nothing written. The table is read from the real
parsers, so a new option with a bare ``type=int`` fails here until it gets a rule."""
import argparse
import subprocess
import sys

import pytest

from dc2core import options as o
from dc2core.cli import build_parser

RULES = {  # rule -> values it must refuse
    o.POS_INT: ["0", "-3", "1.5", "x"],
    o.NONNEG_INT: ["-1", "2.5", "x"],
    o.POS_FLOAT: ["0", "-0.5", "nan", "inf", "x"],
    o.NONNEG_FLOAT: ["-0.1", "nan", "x"],
    o.POS_FLOAT_PAIR: ["1", "0,2", "1,-2", "1,nan", "x,y", "1,2,3"],
}
#: The least each command needs besides the option under test (nothing is read: parsing fails first).
REQUIRED = {
    "reconstruct": ["IN.igs.mha", "--out", "{out}"],
    "compound": ["IN.igs.mha", "--out", "{out}"],
    "batch": ["IN", "--out", "{out}"],
    "evaluate": ["--method", "linear", "--data", "D", "--out", "{out}"],
    "simulate": ["--out", "{out}"],
    "simulate-dataset": ["--out", "{out}", "--patients", "1"],
    "train": ["--data", "D", "--out", "{out}"],
    "calibrate": ["IN.igs.mha", "--out", "{out}"],
    "inspect": ["IN.igs.mha"],  # writes nothing: {out} must stay absent all the same
    "train-segmentation": ["--data", "D", "--out", "{out}"],
    "live": ["--out", "{out}"],
    "export-onnx": ["M.safetensors"],
    "train-speckle": ["--data", "D", "--out", "{out}"],
    "ensemble-segmentation": ["M.safetensors", "--out", "{out}"],
}


def _subparsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def _rule_of(action):
    if action.type in RULES:
        return action.type
    name = getattr(action.type, "__name__", "")
    return "device" if name == "device_name" else None


def _table():
    rows = []
    for cmd, p in _subparsers().items():
        for a in p._actions:
            if not a.option_strings or a.type is None:
                continue
            rule = _rule_of(a)
            values = ["tpu", "cuda:x"] if rule == "device" else RULES.get(rule, [])
            for v in values:
                rows.append((cmd, a.option_strings[0], a.nargs, v))
    return rows


def test_every_command_is_in_the_table():
    assert set(_subparsers()) == set(REQUIRED)


def test_every_typed_option_has_a_rule():
    bare = [(cmd, a.option_strings[0]) for cmd, p in _subparsers().items() for a in p._actions
            if a.option_strings and a.type is not None and _rule_of(a) is None
            and getattr(a.type, "__name__", "") not in ("parse", "_ints", "choice")]
    assert bare == []
    assert len(_table()) > 80  # every command's numeric options are in it


@pytest.mark.parametrize("cmd, flag, nargs, value", _table())
def test_bad_value_one_line_exit_2_nothing_written(cmd, flag, nargs, value, tmp_path, capsys):
    from dc2core.cli import main

    out = tmp_path / "out"
    argv = [cmd] + [x.format(out=out) for x in REQUIRED[cmd]]
    argv += [flag] + [value] * (nargs if isinstance(nargs, int) else 1)  # argparse checks every occurrence
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"dc2 {cmd}: error: argument {flag}") and repr(value) in err[0], err[0]
    assert any(word in err[0] for word in ("must be", "invalid")), err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_python_api_names_the_option():
    from dc2core.errors import DC2Error

    with pytest.raises(DC2Error, match="batch_size must be an integer >= 1, got 0"):
        o.Options(batch_size=0)
    with pytest.raises(DC2Error, match="voxel_mm must be a finite number > 0"):
        o.Options(voxel_mm=float("nan"))
    with pytest.raises(DC2Error, match="unknown option"):
        o.Options().with_(spacing=0.5)
    assert o.Options(fill_holes_mm=0).compound_config().fill_holes_mm == 0


def test_subprocess_batch_size_zero(tmp_path):
    """The defect as reported: `dc2 reconstruct x --out o --batch-size 0` printed a traceback."""
    r = subprocess.run([sys.executable, "-m", "dc2core", "reconstruct", "x.igs.mha", "--out", str(tmp_path / "o"),
                        "--batch-size", "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("dc2 reconstruct: error: argument --batch-size: must be an integer >= 1, got '0' "
                                "(see dc2 reconstruct --help)")
    assert not (tmp_path / "o").exists()
