"""`dc2 inspect`: what DC2 reads from sweep files, run as the user runs it (a real `dc2` process)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dc2core.io import write_plus_metafile
from dc2core.simulate.case import simulate_sweep

sys.path.insert(0, str(Path(__file__).parent / "io"))
from dicomfactory import region, write_us_cine  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _dc2(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "dc2core", *map(str, args)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    s = simulate_sweep(3, n_frames=10, height=80, width=100)
    write_plus_metafile(s, d / "tracked.igs.mha", write_masks=True)
    write_us_cine(d / "cine.dcm", s.frames, regions=[region(0, 0, 99, 79, *s.spacing)], frame_time_ms=50)
    write_us_cine(d / "capture.dcm", s.frames, pixel_spacing=(1.0, 1.0))  # a screen capture's 1\\1 placeholder
    return d, s


def test_inspect_says_what_each_reader_found_and_writes_nothing(files):
    d, s = files
    before = sorted(p.name for p in d.iterdir())
    r = _dc2("inspect", "tracked.igs.mha", "cine.dcm", "capture.dcm", "--json", cwd=d)
    assert r.returncode == 0, r.stderr
    tracked, cine, ph = (json.loads(line) for line in r.stdout.splitlines())
    assert tracked["format"] == "plus-metafile" and tracked["compound"] == "yes" and tracked["reconstruct"] == "yes"
    assert tracked["frames"] == 10 and tracked["frame_size"] == [100, 80] and tracked["masks"] > 0
    assert tracked["pixel_spacing_mm"] == pytest.approx(list(s.spacing)) and tracked["tracking"]["sweep_length_mm"] > 0
    assert cine["format"] == "dicom" and cine["spacing_source"] == "ultrasound region" and cine["tracking"] is None
    assert cine["compound"].startswith("no: no tracking") and cine["reconstruct"] == "yes"
    assert cine["timing"] == {"duration_s": pytest.approx(0.45), "frames_per_s": pytest.approx(20.0)}
    assert ph["spacing_placeholder"] and ph["reconstruct"].startswith("no: the pixel spacing is a placeholder")
    assert sorted(p.name for p in d.iterdir()) == before  # nothing written


def test_inspect_goes_on_past_an_unreadable_input_and_exits_2(files):
    d, _ = files
    (d / "broken.igs.mha").write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 4\n")
    r = _dc2("inspect", "broken.igs.mha", "cine.dcm", cwd=d)
    assert r.returncode == 2
    assert r.stderr.startswith("dc2: error: broken.igs.mha") and len(r.stderr.strip().splitlines()) == 1
    assert "cine.dcm: dicom, case 'cine'" in r.stdout and "reconstruct   yes" in r.stdout
    # the options of reconstruct / compound apply: a pixel size replaces the placeholder
    r = _dc2("inspect", "capture.dcm", "--pixel-spacing", "0.3", "0.3", cwd=d)
    assert r.returncode == 0 and "0.3 x 0.3 mm from spacing=" in r.stdout and "reconstruct   yes" in r.stdout


def test_inspect_batch_goes_through_what_dc2_batch_would_run(files):
    d, _ = files
    (d / "m.csv").write_text("case,path,pixel_spacing\nfirst,tracked.igs.mha,\nshot,capture.dcm,0.25 0.25\n")
    r = _dc2("inspect", "--batch", "m.csv", "--json", cwd=d)
    assert r.returncode == 0, r.stderr
    first, shot = (json.loads(line) for line in r.stdout.splitlines())
    assert first["batch_case"] == "first" and first["compound"] == "yes"
    assert shot["batch_case"] == "shot" and shot["pixel_spacing_mm"] == [0.25, 0.25] and shot["reconstruct"] == "yes"
    # the text names each case as dc2 batch names its folder, and a row's sweep angle
    (d / "m2.csv").write_text("case,path,sweep_angle_deg\nfirst,tracked.igs.mha,31.5\n")
    r = _dc2("inspect", "--batch", "m2.csv", cwd=d)
    assert "case 'first' (dc2 batch writes OUT/first/)" in r.stdout and "sweep angle   31.5 deg given" in r.stdout
    # a reader that stops early (| head) is no error
    many = " ".join(["tracked.igs.mha"] * 400)  # more than a pipe holds, so that the writer meets the closed pipe
    r = subprocess.run(f"{sys.executable} -m dc2core inspect {many} | head -1", shell=True, cwd=d,
                       capture_output=True, text=True, timeout=300)
    assert r.stdout.count("\n") == 1 and "Broken pipe" not in r.stderr


def test_inspect_batch_recursive_sees_the_cases_below(tmp_path, files):
    import shutil

    d, _ = files
    (tmp_path / "P01" / "visit1").mkdir(parents=True)
    shutil.copy(d / "cine.dcm", tmp_path / "P01" / "visit1" / "IM0001")
    r = _dc2("inspect", "--batch", ".", "--recursive", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (case,) = (json.loads(line) for line in r.stdout.splitlines())
    assert case["batch_case"] == "P01__visit1__IM0001" and case["reconstruct"] == "yes"
    r = _dc2("inspect", "--batch", ".", "--json", cwd=tmp_path)
    assert r.returncode == 2 and "--recursive searches them" in r.stderr and not r.stdout
    r = _dc2("inspect", ".", "--recursive", cwd=tmp_path)
    assert r.returncode == 2 and "--recursive goes with --batch" in r.stderr
