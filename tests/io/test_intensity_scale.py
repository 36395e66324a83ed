"""Frames that are not 8-bit reach the pipeline on the 0..255 B-mode scale (``to_bmode_scale``):
12- and 16-bit PLUS files, normalised float stacks, signed dB images (NaN: refused by ``Sweep``)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.io import read_sweep
from dc2core.io.itk import read_image
from dc2core.io.read import to_bmode_scale
from dc2core.sweep import Sweep
from mhafactory import make_mha, plus_fields

ROOT = Path(__file__).resolve().parents[2]


def _sphere():
    sys.path.insert(0, str(ROOT / "tests"))
    from test_compounding import sphere_sweep

    return sphere_sweep(t=30, step=0.4)[0]


def _sweep(frames) -> Sweep:
    return Sweep(frames=np.asarray(frames), spacing=(0.5, 0.5), meta={"source": "x.mha"})


def test_eight_bit_and_0_255_frames_are_left_as_they_are():
    u8 = _sweep(np.arange(60, dtype=np.uint8).reshape(1, 6, 10))
    assert to_bmode_scale(u8) is u8
    f = _sweep(np.linspace(0, 255, 60, dtype=np.float32).reshape(1, 6, 10))
    assert to_bmode_scale(f) is f  # float 0..255 (DC2's own, or 8-bit data stored wider)


@pytest.mark.parametrize("values, full, want_max", [
    (np.arange(0, 4096, 4), 4095.0, 255.0 * 4092 / 4095),  # a 12-bit scanner in uint16
    (np.arange(0, 46337, 256), 65535.0, 255.0 * 46336 / 65535),  # 8-bit data shifted into 16 bits
    (np.arange(0, 700, 7), 1023.0, 255.0 * 693 / 1023),  # 10-bit
])
def test_whole_numbers_above_255_are_read_on_their_bit_depths_full_scale(values, full, want_max):
    s = to_bmode_scale(_sweep(values.astype(np.float32).reshape(1, 2, -1)))
    assert s.meta["intensity"]["full_scale"] == [0.0, full]
    assert s.frames.dtype == np.float32 and s.frames.min() == 0
    assert s.frames.max() == pytest.approx(want_max, rel=1e-6)
    assert "0..255" in s.meta["intensity"]["note"]


def test_normalised_floats_signed_db_and_fractional_amplitudes():
    unit = to_bmode_scale(_sweep(np.linspace(0, 0.7, 50, dtype=np.float32).reshape(1, 2, -1)))
    assert unit.meta["intensity"]["scale"] == 255.0 and unit.frames.max() == pytest.approx(0.7 * 255)
    db = to_bmode_scale(_sweep(np.linspace(-60, 0, 50, dtype=np.float32).reshape(1, 2, -1)))  # log-compressed dB
    assert db.frames.min() == 0 and db.frames.max() == pytest.approx(255)
    amp = to_bmode_scale(_sweep(np.linspace(0, 1000.5, 50, dtype=np.float32).reshape(1, 2, -1)))  # not whole numbers
    assert amp.meta["intensity"]["full_scale"] == [0.0, 1000.5] and amp.frames.max() == pytest.approx(255)


def test_a_12_bit_plus_file_compounds_like_its_8_bit_original(tmp_path):
    """A tracked PLUS file of MET_USHORT frames (x 16: 12-bit) through `dc2 compound` as a process:
    the same volume as the 8-bit file's, and report.json says what was done."""
    sweep = _sphere()
    ff = plus_fields(sweep.poses, sweep.spacing)
    p8 = make_mha(tmp_path / "u8.igs.mha", sweep.frames, ff)
    p12 = make_mha(tmp_path / "u12.igs.mha", sweep.frames.astype(np.uint16) * 16, ff)
    vols = {}
    for p in (p8, p12):
        out = tmp_path / p.name.split(".")[0]
        r = subprocess.run([sys.executable, "-m", "dc2core", "compound", str(p), "--out", str(out),
                            "--no-segmentation", "--progress-format", "none"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        vols[p.name] = (read_image(out / "volume.nii.gz")[0], json.loads((out / "report.json").read_text()))
    (v8, r8), (v12, r12) = vols["u8.igs.mha"], vols["u12.igs.mha"]
    assert r8["intensity"] is None
    assert r12["intensity"]["full_scale"] == [0.0, 4095.0] and r12["intensity"]["input_range"] == [800.0, 3200.0]
    assert any("0..255 B-mode scale" in w for w in r12["warnings"]) and r12["trust"] == r8["trust"]
    assert v12.shape == v8.shape
    # 200 and 50 -> 3200 and 800 -> 199.3 and 49.8: the same volume within the 12-bit rounding
    np.testing.assert_allclose(np.asarray(v12, np.float32), np.asarray(v8, np.float32) * 4080 / 4095, atol=1.0)


def test_a_normalised_float_nifti_stack_reads_on_the_0_255_scale(tmp_path):
    """A float stack in 0..1 (as Python pipelines write) used to read as black ("no imaging field")."""
    frames = np.random.default_rng(0).uniform(0.1, 0.9, size=(5, 20, 30)).astype(np.float32)
    img = sitk.GetImageFromArray(frames)
    img.SetSpacing((0.3, 0.3, 1.0))
    sitk.WriteImage(img, str(tmp_path / "stack.nii.gz"))
    s = read_sweep(tmp_path / "stack.nii.gz")
    np.testing.assert_allclose(s.frames, frames * 255, rtol=1e-6)
    assert s.meta["intensity"]["scale"] == 255.0
