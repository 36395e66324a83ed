"""SlicerDC2Lib.runner: the dc2 command line, the JSON-lines protocol, cancel, and real dc2 runs."""
import os
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from slicer_testlib import REPO

from SlicerDC2Lib import results
from SlicerDC2Lib.runner import DC2Options, DC2Process, ProgressEvent, build_command, parse_progress_line

PY = sys.executable


# -- command line -------------------------------------------------------------------
AUTO = ["--device", "auto"]


@pytest.mark.parametrize("options, expected_tail", [
    (DC2Options(), AUTO),
    (DC2Options(command="compound"), AUTO),
    (DC2Options(model=Path("m.safetensors")), ["--model", "m.safetensors"] + AUTO),
    (DC2Options(calibration=Path("devset.xml")), ["--calibration", "devset.xml"] + AUTO),
    (DC2Options(masks=Path("a_mask.igs.mha")), ["--masks", "a_mask.igs.mha"] + AUTO),
    (DC2Options(pixel_spacing=(0.2, 0.3)), ["--pixel-spacing", "0.2", "0.3"] + AUTO),
    (DC2Options(voxel_size=0.5, stride=4), ["--voxel-size", "0.5", "--stride", "4"] + AUTO),
    (DC2Options(sweep_angle=24.5), ["--sweep-angle", "24.5"] + AUTO),
    (DC2Options(orientation_sensor="OrientationSensorToTracker"),
     ["--orientation-sensor", "OrientationSensorToTracker"] + AUTO),
    (DC2Options(device="cuda"), ["--device", "cuda"]),
    (DC2Options(segmentation=False, overwrite=True), AUTO + ["--no-segmentation", "--overwrite"]),
    (DC2Options(extra_args=("--anchor", "first-pose")), AUTO + ["--anchor", "first-pose"]),
])
def test_build_command(options, expected_tail):
    cmd = build_command("in.igs.mha", "out", options, python="/opt/py")
    assert cmd[:8] == ["/opt/py", "-m", "dc2core", options.command, "in.igs.mha", "--out", "out",
                       "--progress-format"]
    assert cmd[8] == "jsonl"
    assert cmd[9:] == expected_tail


@pytest.mark.parametrize("command", ["reconstruct", "compound"])
def test_built_commands_are_what_dc2_parses(command):
    """Every flag the module sends is one the real `dc2` parser takes, with the value meant."""
    from dc2core.cli import build_parser

    opts = DC2Options(command=command, model=Path("m.safetensors") if command == "reconstruct" else None,
                      calibration=Path("devset.xml"),
                      pixel_spacing=(0.2, 0.3), voxel_size=0.5, stride=2 if command == "reconstruct" else None,
                      sweep_angle=31.0 if command == "reconstruct" else None,
                      device="cpu", segmentation=False, overwrite=True)
    args = build_parser().parse_args(build_command("in.igs.mha", "out", opts)[3:])
    assert args.pixel_spacing == [0.2, 0.3] and args.voxel_mm == 0.5 and args.device == "cpu"
    assert args.no_segmentation and args.overwrite and args.progress_format == "jsonl"
    assert args.calibration == "devset.xml"
    if command == "reconstruct":
        assert args.stride == 2 and args.model == "m.safetensors" and args.sweep_angle_deg == 31.0


def test_the_module_offers_dc2s_devices():
    from dc2core.options import DEVICES
    from SlicerDC2Lib import runner

    assert runner.DEVICES == DEVICES and "auto" in DEVICES


def test_build_command_defaults_to_this_python():
    assert build_command("a", "b")[0] == sys.executable


@pytest.mark.parametrize("kwargs, match", [
    ({"device": "tpu"}, "device"),
    ({"voxel_size": 0.0}, "voxel_mm"),
    ({"voxel_size": -1.0}, "voxel_mm"),
    ({"stride": 0}, "stride"),
    ({"stride": 1.5}, "stride"),
    ({"sweep_angle": -2.0}, "sweep_angle_deg"),
    ({"sweep_angle": 20.0, "orientation_sensor": "OrientationSensorToTracker"}, "not both"),
    ({"pixel_spacing": (0.1,)}, "pixel_spacing"),
    ({"pixel_spacing": (0.1, -0.2)}, "pixel_spacing"),
    ({"command": ""}, "subcommand"),
    ({"command": "reconstruct; rm -rf /"}, "subcommand"),
])
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DC2Options(**kwargs)


# -- protocol -----------------------------------------------------------------------
@pytest.mark.parametrize("line, expected", [
    ('{"event": "stage", "stage": "infer", "total": 40}\n', ProgressEvent("stage", stage="infer", total=40)),
    ('{"event": "progress", "stage": "infer", "done": 12, "total": 40}', ProgressEvent("progress", "infer", 12, 40)),
    ('{"event": "message", "text": "fan not found"}', ProgressEvent("message", text="fan not found")),
    ('{"event": "done", "frames": 12}', ProgressEvent("done", data={"frames": 12})),
    ("dc2: error: x.mha: bad header", ProgressEvent("text", text="dc2: error: x.mha: bad header")),
    ('{"event": "unknown"}', ProgressEvent("text", text='{"event": "unknown"}')),
    ("[1, 2]", ProgressEvent("text", text="[1, 2]")),
    ('{"event": "progress", "done": "x", "total": null}', ProgressEvent("progress", done=None, total=None)),
    ("   \n", None),
])
def test_parse_progress_line(line, expected):
    assert parse_progress_line(line) == expected


@pytest.mark.parametrize("done, total, fraction", [(0, 40, 0.0), (10, 40, 0.25), (40, 40, 1.0), (50, 40, 1.0),
                                                   (3, 0, None), (3, None, None)])
def test_fraction(done, total, fraction):
    assert ProgressEvent("progress", done=done, total=total).fraction == fraction


def _child(code: str) -> list[str]:
    return [PY, "-c", textwrap.dedent(code)]


def test_events_from_dc2core_progress_in_a_child():
    """The parser against the real emitter (dc2core.progress.Progress) in a child process."""
    cmd = _child("""
        import time
        from dc2core.progress import Progress
        p = Progress("jsonl")
        p.stage("infer", 3)
        for i in range(1, 4):
            p.update(i, 3)
            time.sleep(0.12)
        p.message("a note")
        print("stdout is not the protocol")
    """)
    events = []
    result = DC2Process(cmd, out_dir=REPO, cwd=REPO).wait(on_event=events.append, timeout=60)
    assert result.ok, result.error_text()
    assert events[0] == ProgressEvent("stage", stage="infer", total=3)
    progress = [e for e in events if e.kind == "progress"]
    assert progress[-1] == ProgressEvent("progress", stage="infer", done=3, total=3)
    assert [e.text for e in events if e.kind == "message"] == ["a note"]
    assert result.messages == ["a note"]


def test_failure_reports_the_last_error_line():
    cmd = _child("""
        import sys
        print("Traceback (most recent call last):", file=sys.stderr)
        print("dc2: error: in.mha: something specific", file=sys.stderr)
        sys.exit(2)
    """)
    result = DC2Process(cmd, out_dir=".").wait(timeout=60)
    assert result.returncode == 2 and not result.ok and not result.cancelled
    assert result.error_text() == "in.mha: something specific"


def test_cannot_start_a_missing_program():
    with pytest.raises(RuntimeError, match="cannot start"):
        DC2Process(["/nonexistent/python", "-m", "dc2core"], out_dir=".")


@pytest.mark.skipif(os.name != "posix", reason="checks the process group with os.kill(pid, 0)")
def test_cancel_stops_the_child_and_its_own_children(tmp_path):
    pid_file = tmp_path / "grandchild.pid"
    cmd = _child(f"""
        import json, subprocess, sys, time
        g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        open({str(pid_file)!r}, "w").write(str(g.pid))
        print(json.dumps({{"event": "stage", "stage": "infer", "total": 100}}), file=sys.stderr, flush=True)
        time.sleep(120)
    """)
    proc = DC2Process(cmd, out_dir=tmp_path)
    t0 = time.monotonic()
    seen = []
    result = proc.wait(on_event=seen.append, should_cancel=lambda: bool(seen) and pid_file.exists(), timeout=60)
    assert result.cancelled and not result.ok
    assert result.error_text() == "cancelled by the user"
    assert time.monotonic() - t0 < 30
    grandchild = int(pid_file.read_text())
    for _ in range(50):  # the grandchild got SIGTERM with its group; give it a moment to go
        try:
            os.kill(grandchild, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("the grandchild process survived the cancel")


def test_timeout_cancels():
    proc = DC2Process(_child("import time; time.sleep(60)"), out_dir=".")
    result = proc.wait(timeout=0.5)
    assert result.cancelled


# -- the real dc2 -------------------------------------------------------------------
def test_real_dc2_reconstruct_error_reaches_the_user(tracked_sweep_file, tmp_path):
    """dc2 reads the real input, fails on the model file, and the runner shows dc2's own message."""
    missing = tmp_path / "no_such_model.safetensors"
    cmd = build_command(tracked_sweep_file, tmp_path / "out", DC2Options(model=missing))
    result = DC2Process(cmd, cwd=REPO).wait(timeout=300)
    assert result.returncode == 2, result.stderr_tail
    assert "no_such_model.safetensors" in result.error_text()
    assert not (tmp_path / "out").exists()


def test_real_dc2_unknown_command_fails_cleanly(tmp_path):
    cmd = build_command("x.igs.mha", tmp_path / "out", DC2Options(command="no-such-command"))
    result = DC2Process(cmd, cwd=REPO).wait(timeout=120)
    assert result.returncode == 2
    assert "no-such-command" in result.error_text()


def _run_real_dc2(command, sweep_file, tmp_path):
    """Run the real `dc2 COMMAND` child through the runner; return (events, outputs, volume
    geometry) after checking what every run must give: success, a segmentation on the
    volume's grid, and the RAS placement that nibabel reads from the file."""
    import nibabel

    out_dir = tmp_path / "out"
    events = []
    cmd = build_command(sweep_file, out_dir, DC2Options(command=command))
    result = DC2Process(cmd, cwd=REPO).wait(on_event=events.append, timeout=300)
    assert result.ok, result.error_text()
    out = results.collect_outputs(out_dir)
    assert out.segmentation is not None, "masks were given beside the input"
    vol = results.read_geometry(out.volume)
    assert vol.same_grid(results.read_geometry(out.segmentation))
    np.testing.assert_allclose(results.ijk_to_ras(vol), nibabel.load(str(out.volume)).affine, atol=1e-4)
    return events, out, vol


def test_real_dc2_compound_end_to_end(tracked_sweep_file, tmp_path):
    """Tracked sweep -> dc2 compound in a child -> outputs read back and placed in RAS."""
    import nibabel

    events, out, vol = _run_real_dc2("compound", tracked_sweep_file, tmp_path)
    assert any(e.kind == "stage" for e in events)
    # the disc sits in the middle of every frame: the labelled voxels' RAS centre is the
    # frame centre (x = 11.75 mm, y = 9.75 mm in LPS image coordinates) flipped to RAS
    lab = np.asarray(nibabel.load(str(out.segmentation)).dataobj) > 0
    assert lab.any()
    ijk = np.argwhere(lab).mean(axis=0)
    centre_ras = results.ijk_to_ras(vol) @ np.r_[ijk, 1.0]
    np.testing.assert_allclose(centre_ras[:2], [-(47 * 0.5) / 2, -(39 * 0.5) / 2], atol=1.0)
    assert isinstance(out.report, dict) and out.report


def test_real_dc2_reconstruct_with_the_bundled_model(tracked_sweep_file, tmp_path):
    """The module's main job: sweep -> `dc2 reconstruct` child (bundled DC2-Net, no tracking used)
    -> volume, segmentation and trajectory read back, RAS placement as nibabel reads it."""
    events, out, vol = _run_real_dc2("reconstruct", tracked_sweep_file, tmp_path)
    assert any(e.kind == "done" for e in events)
    traj = results.read_trajectory_csv(tmp_path / "out" / "trajectory.csv")
    assert traj.shape == (12, 4, 4)
    np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-9)  # world = frame 0's image frame
