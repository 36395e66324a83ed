"""A PLUS user's own files through the real `dc2` commands: the recording, its device set and
nothing else (issue #15). PLUS's answers are computed as in tests/io/test_plus_real.py."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dc2core.io import read_calibration, read_plus_settings, read_sweep
from dc2core.io.itk import read_image

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "io"))
from mhafactory import PLUS_DATA  # noqa: E402
from test_plus_real import _plus_grid, _plus_nearest_mean  # noqa: E402

MHA = PLUS_DATA / "NwirePhantomFreehand.igs.mha"
NRRD = PLUS_DATA / "NwirePhantomFreehand.igs.nrrd"
XML = PLUS_DATA / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"


def dc2(*args, cwd):
    return subprocess.run([sys.executable, "-m", "dc2core", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_one_file_gives_one_command_and_plus_s_volume(tmp_path):
    """`dc2 compound rec --calibration devset --plus-settings devset`: PLUS's grid, voxels and values
    (nearest neighbour here: the reference paste is PLUS's nearest-neighbour one)."""
    r = dc2("compound", MHA, "--calibration", XML, "--plus-settings", XML, "--interpolation", "nearest",
            "--no-segmentation", "--out", "vol", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "vol" / "report.json").read_text())
    assert rep["calibration"]["rigid"] is False and rep["calibration"]["max_corner_displacement_mm"] > 0.5
    assert rep["compounding"]["spacing_mm"] == [0.5, 0.5, 0.5] and rep["compounding"]["oriented"] is False
    assert rep["compounding"]["interpolation"] == "nearest"  # the flag wins over the device set's LINEAR
    cov, grid = read_image(tmp_path / "vol" / "coverage.nii.gz")
    img, _ = read_image(tmp_path / "vol" / "volume.nii.gz")
    st = read_plus_settings(XML)
    sweep = read_sweep(MHA, calibration=XML)
    from dc2core.io import plus_imaging_field

    a, sp = sweep.pixel_to_world(), np.array(st["output_spacing_mm"])
    origin, size = _plus_grid(a, st["clip_rectangle_origin_px"], st["clip_rectangle_size_px"], sweep.shape, sp)
    np.testing.assert_allclose(grid.origin, origin, atol=1e-4)  # NIfTI stores float32
    np.testing.assert_allclose(grid.direction, np.eye(3), atol=1e-6)
    ref, count = _plus_nearest_mean(sweep.frames, a, plus_imaging_field(st, sweep.shape), origin, sp, np.array(grid.size))
    same = count == cov
    assert same.mean() > 0.9999
    np.testing.assert_allclose(img[same], ref[same], atol=1e-3)


def test_nrrd_layout_compounds_like_the_metafile(tmp_path):
    r = dc2("compound", NRRD, "--calibration", XML, "--plus-settings", XML, "--no-segmentation", "--out", "v",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "v" / "report.json").read_text())
    assert rep["frames"] > 1 and rep["volume"]["spacing_mm"] == [0.5, 0.5, 0.5]


@pytest.mark.parametrize("command, needs", [
    ("compound", ["ProbeToTracker", "--calibration"]),  # tracked: the tracking needs the calibration
    ("reconstruct", ["placeholder", "--pixel-spacing", "--calibration"]),  # sensorless: the pixel size does
])
def test_without_calibration_one_line_names_what_to_pass(tmp_path, command, needs):
    r = dc2(command, MHA, "--out", "o", "--no-segmentation", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip().splitlines()
    assert len(line) == 1 and all(n in line[0] for n in needs), r.stderr
    assert not (tmp_path / "o").exists() and list(tmp_path.iterdir()) == []


def test_sensorless_ignores_tracking_it_cannot_use(tmp_path):
    """--pixel-spacing but no calibration: the ProbeToTracker tracking cannot be used; reconstruct
    runs anyway, says so in report.json, and reports no metrics against it."""
    r = dc2("reconstruct", MHA, "--pixel-spacing", "0.2", "0.2", "--no-segmentation", "--voxel-size", "1", "--out", "o",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["tracking_ignored"] and "metrics_vs_tracking" not in rep
    assert rep["pixel_spacing_mm"] == [0.2, 0.2]


def test_sensorless_with_the_calibration_is_measured_against_plus_tracking(tmp_path):
    r = dc2("reconstruct", MHA, "--calibration", XML, "--no-segmentation", "--voxel-size", "1", "--out", "o", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["tracking_ignored"] is None and np.isfinite(rep["metrics_vs_tracking"]["final_drift_mm"])
    assert rep["calibration"]["transform"] == "ImageToProbe"


def test_device_set_with_transducer_to_probe_only_compounds_as_with_image_to_probe(tmp_path):
    """PLUS's "calibrated for any imaging depth" layout (issue F4): the recording carries a per-frame
    ImageToTransducerTransform (vtkPlusUsDevice), the device set only TransducerToProbe. The same
    recording and calibration split that way give the volume of the ImageToProbe device set."""
    cal = read_calibration(XML).pixel_to_probe
    a = np.diag([0.078, 0.074, 0.078, 1.0])  # what vtkPlusUsDevice::CalculateImageToTransducer writes
    a[:2, 3] = -np.array([410.0, -15.0]) * a[[0, 1], [0, 1]]
    b = cal @ np.linalg.inv(a)
    head, sep, data = MHA.read_bytes().partition(b"ElementDataFile = LOCAL\n")
    n = int(head.split(b"DimSize = ")[1].split()[2])
    mat = " ".join(repr(float(v)) for v in a.ravel())
    extra = "".join(f"Seq_Frame{k:04d}_ImageToTransducerTransform = {mat}\nSeq_Frame{k:04d}_ImageToTransducerTransform"
                    f"Status = OK\n" for k in range(n)).encode()
    (tmp_path / "rec.igs.mha").write_bytes(head + extra + sep + data)
    rows = " ".join(repr(float(v)) for v in b.ravel())
    (tmp_path / "devset.xml").write_text('<PlusConfiguration version="2.1"><CoordinateDefinitions><Transform '
                                         f'From="Transducer" To="Probe" Matrix="{rows}"/></CoordinateDefinitions>'
                                         "</PlusConfiguration>")
    for rec, dev, out in ((tmp_path / "rec.igs.mha", "devset.xml", "td"), (MHA, XML, "ip")):
        r = dc2("compound", rec, "--calibration", dev, "--plus-settings", XML, "--no-segmentation", "--out", out,
                cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "td" / "report.json").read_text())
    assert rep["calibration"]["transforms"] == ["TransducerToProbe"] and rep["calibration"]["rigid"] is False
    img, grid = read_image(tmp_path / "td" / "volume.nii.gz")
    ref, ref_grid = read_image(tmp_path / "ip" / "volume.nii.gz")
    assert tuple(grid.size) == tuple(ref_grid.size)
    np.testing.assert_allclose(grid.origin, ref_grid.origin, atol=1e-4)
    assert (np.abs(img - ref) <= 1e-3).mean() > 0.9999
    bad = dc2("compound", MHA, "--calibration", "devset.xml", "--no-segmentation", "--out", "no", cwd=tmp_path)
    line = bad.stderr.strip().splitlines()  # the original recording has no ImageToTransducer: one line, both files
    assert bad.returncode == 2 and len(line) == 1 and "devset.xml does not link Image to Probe" in line[0]
    assert str(MHA) in line[0] and "Image is in no transform" in line[0], bad.stderr
