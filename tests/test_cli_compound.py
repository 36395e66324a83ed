"""`dc2 compound`: in process and as a real subprocess, on PLUS metafiles written by dc2core.io."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.io import write_plus_metafile
from dc2core.io.itk import read_image

from test_compounding import CENTRE, RADIUS, sphere_sweep

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plus_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    sweep, _ = sphere_sweep(t=40, step=0.4)
    path = d / "case.igs.mha"
    write_plus_metafile(sweep, path, write_masks=True)
    return path


def test_compound_writes_volume_coverage_segmentation_report(plus_file, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["compound", str(plus_file), "--out", str(out), "--voxel-size", "0.5", "--progress-format", "none"])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["coverage.nii.gz", "prostate_surface.vtk", "report.json", "segmentation.nii.gz", "volume.nii.gz"]
    report = json.loads((out / "report.json").read_text())
    assert report["command"] == "compound" and report["trajectory"] == "tracked"
    assert report["frames"] == 40 and report["segmentation"]["source"] == "given"
    assert report["segmentation"]["prostate_volume_cc"] == report["prostate_volume_cc"] > 0
    # the segmentation's surface beside it, enclosing about the labelmap's volume
    assert report["files"]["surface"] == "prostate_surface.vtk" and report["surface"]["space"] == "LPS"
    assert report["surface"]["volume_cc"] == pytest.approx(report["prostate_volume_cc"], rel=0.08)
    assert report["volume"]["spacing_mm"] == [0.5, 0.5, 0.5] and 0 < report["volume"]["hit_fraction"] <= 1
    assert report["timings_s"]["total"] >= report["timings_s"]["compound"] > 0
    img, grid = read_image(out / "volume.nii.gz")
    seg, sgrid = read_image(out / "segmentation.nii.gz")
    assert seg.dtype == np.uint8 and seg.shape == img.shape and sgrid.size == grid.size
    k, j, i = np.nonzero(seg)
    assert np.linalg.norm(grid.to_world(np.stack([i, j, k], 1).mean(0)) - CENTRE) < 0.6
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 40
    # the sweep (16 mm) crosses the whole sphere (12 mm): the given outlines start and end outside it
    assert report["segmentation"]["coverage"] == {"end_area_ratio": [0.0, 0.0], "field_edge_fraction": 0.0}
    assert not any("whole gland" in r for r in report["trust"]["reasons"])  # (a 0.9 cc sphere is implausible)


def test_a_sweep_that_starts_and_ends_inside_the_gland_is_doubtful(tmp_path):
    """4 mm of sweep through the middle of a 12 mm sphere: its outlines, given, are 89 % of the
    largest section at both ends, and the volume written is a part of the gland."""
    sweep, _ = sphere_sweep(t=10, step=0.4)
    path = tmp_path / "short.igs.mha"
    write_plus_metafile(sweep, path, write_masks=True)
    assert main(["compound", str(path), "--out", str(tmp_path / "o"), "--progress-format", "none"]) == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["segmentation"]["source"] == "given"
    assert min(report["segmentation"]["coverage"]["end_area_ratio"]) > 0.8
    assert report["trust"]["verdict"] == "doubtful"
    assert any("may not have imaged the whole gland" in r and "first and last frames" in r
               for r in report["trust"]["reasons"])


def test_options_formats_and_refusals(plus_file, tmp_path, capsys):
    out = tmp_path / "o"
    args = ["compound", str(plus_file), "--out", str(out), "--voxel-size", "0.6", "--format", "nrrd", "--no-segmentation",
            "--interpolation", "linear", "--compounding", "max", "--axis-aligned", "--progress-format", "jsonl"]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["coverage.nrrd", "report.json", "volume.nrrd"]
    rep = json.loads((out / "report.json").read_text())
    assert rep["compounding"]["interpolation"] == "linear" and rep["compounding"]["compounding"] == "max"
    assert rep["volume"]["direction"] == np.eye(3).tolist() and rep["volume"]["spacing_mm"] == [0.6] * 3
    err = capsys.readouterr().err
    assert '"event": "done"' in err
    assert main(args) == 2  # exists
    assert "exists already" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--format", "mha"]) == 0
    assert (out / "volume.mha").exists() and not (out / "volume.nrrd").exists()
    assert main(["compound", str(plus_file), "--out", str(tmp_path / "m"), "--voxel-size", "0.01",
                 "--max-memory-gb", "0.1", "--progress-format", "none"]) == 2
    assert "would fit" in capsys.readouterr().err and not (tmp_path / "m").exists()


def test_without_masks_the_bundled_network_segments(plus_file, tmp_path):
    out = tmp_path / "o"  # the bundled segmentation model ships in dc2core/weights/
    assert main(["compound", str(plus_file), "--out", str(out), "--no-masks", "--progress-format", "none"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["segmentation"]["source"] == "predicted"
    # the bundled seventh version is the sixth fine-tuned, and says so (docs/segmentation.md, "A field cut")
    assert rep["segmentation"]["model"]["bundled"] and "sixth" in rep["segmentation"]["model"]["fine_tuned_from"]["path"]
    assert rep["segmentation"]["model"]["path"].endswith("prostate_seg.safetensors")
    assert rep["segmentation"]["model"]["mirror_average"] is True  # the default: the frames and their mirror
    assert (out / "segmentation.nii.gz").exists()


def test_no_segmentation_zoom_turns_the_zoomed_pass_off(plus_file, tmp_path):
    """A network trained on frames of a smaller extent than these zooms to the gland (report.json
    says where); --no-segmentation-zoom keeps it on the whole frame."""
    from dc2core.segmentation import SegConfig, new_segmentation_model, save_segmentation_model

    net = new_segmentation_model(SegConfig(size=32, context=1, channels=(4, 8, 16), strides=(2, 2)), seed=0)
    net.provenance["frame_extent_mm"] = [5.0, 5.0]
    model = save_segmentation_model(net, tmp_path / "small.safetensors", provenance=net.provenance)
    base = ["compound", str(plus_file), "--no-masks", "--segmentation-model", str(model), "--progress-format", "none"]
    assert main(base + ["--out", str(tmp_path / "z")]) == 0
    zoom = json.loads((tmp_path / "z" / "report.json").read_text())["segmentation"]["model"]["zoom"]
    assert zoom["grid"][0] > 32 and len(zoom["window_px"]) == 4
    assert main(base + ["--out", str(tmp_path / "w"), "--no-segmentation-zoom"]) == 0
    assert json.loads((tmp_path / "w" / "report.json").read_text())["segmentation"]["model"]["zoom"] is None


def _dc2(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "dc2core", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_no_segmentation_mirror_runs_the_network_once_per_frame(plus_file, tmp_path):
    """--no-segmentation-mirror reaches the network: report.json says so, and the segmentation
    changes (the mean with the mirrored frames' probabilities is gone)."""
    base = ["compound", str(plus_file), "--no-masks", "--progress-format", "none"]
    assert main(base + ["--out", str(tmp_path / "m")]) == 0
    assert main(base + ["--out", str(tmp_path / "o"), "--no-segmentation-mirror"]) == 0
    rep = {k: json.loads((tmp_path / k / "report.json").read_text())["segmentation"] for k in ("m", "o")}
    assert rep["m"]["model"]["mirror_average"] is True and rep["o"]["model"]["mirror_average"] is False
    assert rep["m"]["confidence"]["margin"] != rep["o"]["confidence"]["margin"]


def test_subprocess_real_command(plus_file, tmp_path):
    r = _dc2("compound", str(plus_file), "--out", "res", "--progress-format", "none", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("volume.nii.gz", "coverage.nii.gz", "segmentation.nii.gz", "report.json"):
        assert (tmp_path / "res" / name).is_file()
    rep = json.loads((tmp_path / "res" / "report.json").read_text())
    expect = 4 / 3 * np.pi * RADIUS ** 3 / 1000
    assert rep["prostate_volume_cc"] == pytest.approx(expect, rel=0.15)


def test_subprocess_untracked_input_fails_cleanly(tmp_path):
    sweep, _ = sphere_sweep(t=5)
    path = tmp_path / "untracked.igs.mha"
    write_plus_metafile(sweep.with_(poses=None), path)
    r = _dc2("compound", str(path), "--out", "res", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dc2: error:") and "tracking" in lines[0]
    assert not (tmp_path / "res").exists() and not list(tmp_path.glob(".res*"))


def test_overwrite_never_deletes_a_folder_of_recordings(plus_file, tmp_path, capsys):
    """`dc2 compound scans/case.igs.mha --out scans --overwrite` deleted scans/, the recording with it
    (a red-team finding): refused before any work, one line naming the folder, nothing lost."""
    import shutil

    scans = tmp_path / "scans"
    scans.mkdir()
    rec = scans / "case.igs.mha"
    shutil.copy(plus_file, rec)
    (scans / "notes.txt").write_text("patient notes")
    rc = main(["compound", str(rec), "--out", str(scans), "--overwrite", "--progress-format", "none"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a DC2 output folder" in err[0] and str(scans) in err[0]
    assert sorted(p.name for p in scans.iterdir()) == ["case.igs.mha", "notes.txt"]
    assert not list(tmp_path.glob(".*partial*"))
