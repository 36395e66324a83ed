"""SlicerDC2Lib.live: the Live mode's command line from an OpenIGTLinkIF connector's settings, and
real `dc2 live` runs through the module's runner against a real pyigtl server in the test process
(it stands where Slicer's server connector, or PLUS Server, stands; 127.0.0.1 only)."""
import os
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from slicer_testlib import REPO, tracked_sweep

from dc2core.errors import StreamError
from SlicerDC2Lib import live, results
from SlicerDC2Lib.runner import ProgressEvent

PY = sys.executable


# -- connector settings -> where dc2 live connects -------------------------------------------------
@pytest.mark.parametrize("connector_type", [1, "server"])
def test_a_server_connector_is_reached_on_this_computer(connector_type):
    t = live.live_target(connector_type, 18945, "ignored.example", name="SlicerServer")
    assert (t.mode, t.host, t.port, t.connector) == ("server", "127.0.0.1", 18945, "SlicerServer")
    assert t.poses_reach_slicer
    assert "127.0.0.1:18945" in t.note() and "'DC2ImageToReference'" in t.note()


@pytest.mark.parametrize("connector_type", [2, "client"])
def test_a_client_connector_shares_its_server(connector_type):
    t = live.live_target(connector_type, 18944, " plus-host.local ", name="PlusClient")
    assert (t.mode, t.host, t.port) == ("client", "plus-host.local", 18944)
    assert not t.poses_reach_slicer
    assert "second client" in t.note() and "does not pass them on" in t.note()


@pytest.mark.parametrize("port", [0, -1, 65536, 100000, 18944.5, None, "18944"])
def test_bad_port_is_refused_with_the_connector_named(port):
    for connector_type in (1, 2):
        with pytest.raises(StreamError, match=r"connector 'C': expected a port between 1 and 65535, found"):
            live.live_target(connector_type, port, "localhost", name="C")


@pytest.mark.parametrize("kwargs, words", [
    ({"connector_type": 0, "port": 18944}, ["Server or Client", "found type 0"]),
    ({"connector_type": "proxy", "port": 18944}, ["found type 'proxy'"]),
    ({"connector_type": 1, "port": 18944, "active": False}, ["not active", "activate it"]),
    ({"connector_type": 2, "port": 18944, "hostname": "  "}, ["client connector", "hostname", "found none"]),
])
def test_unusable_connectors_are_refused(kwargs, words):
    with pytest.raises(StreamError) as e:
        live.live_target(**kwargs, name="C")
    assert "OpenIGTLinkIF connector 'C'" in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_an_inactive_client_connector_does_not_matter_to_dc2_live():
    assert live.live_target(2, 18944, "localhost", active=False).host == "localhost"


def test_defaults_are_dc2_lives_own():
    import dc2core.live

    assert (live.IMAGE_DEVICE, live.TRANSFORM_DEVICE) == (dc2core.live.IMAGE_DEVICE, dc2core.live.TRANSFORM_DEVICE)
    assert live.STOP_READY_STAGE == dc2core.live.STOP_READY_STAGE
    cmd = live.build_live_command(live.live_target(1, 18944), "out", python="/opt/py")
    assert cmd == ["/opt/py", "-m", "dc2core", "live", "--host", "127.0.0.1", "--port", "18944", "--out", "out",
                   "--progress-format", "jsonl", "--image-device", "Image_Reference",
                   "--transform-device", "DC2ImageToReference", "--device", "auto"]


def test_built_command_is_what_dc2_live_parses():
    """Every flag sent is one the real `dc2 live` parser takes, with the value meant."""
    from dc2core.cli import build_parser

    opts = live.LiveOptions(image_device="Image_Probe", transform_device="DC2Pose", frames=40, timeout=2.5,
                            model=Path("m.json"), calibration=Path("devset.xml"), pixel_spacing=(0.2, 0.3),
                            voxel_size=0.5, device="cpu", segmentation=False, overwrite=True)
    target = live.live_target(2, 18944, "plus-host.local")
    args = build_parser().parse_args(live.build_live_command(target, "out", opts)[3:])
    assert (args.host, args.port, args.out) == ("plus-host.local", 18944, "out")
    assert (args.image_device, args.transform_device, args.frames, args.timeout) == ("Image_Probe", "DC2Pose", 40, 2.5)
    assert args.model == "m.json" and args.calibration == "devset.xml" and args.pixel_spacing == [0.2, 0.3]
    assert args.voxel_mm == 0.5 and args.device == "cpu" and args.no_segmentation and args.overwrite
    assert args.progress_format == "jsonl"
    for kw, dest, value in (({"sweep_angle": 31.5}, "sweep_angle_deg", 31.5),
                            ({"orientation_sensor": "OrientationSensorToTracker"}, "orientation_sensor",
                             "OrientationSensorToTracker")):
        args = build_parser().parse_args(live.build_live_command(target, "out", live.LiveOptions(**kw))[3:])
        assert getattr(args, dest) == value


def test_a_server_connector_must_send_the_image_device():
    target = live.live_target(1, 18944, name="S", outgoing=["Needle", "US_Image"])
    with pytest.raises(StreamError) as e:
        live.build_live_command(target, "out")
    assert "'S': expected it to send the image node 'Image_Reference', found outgoing nodes: 'Needle', 'US_Image'" \
        in str(e.value) and "I/O Configuration" in str(e.value)
    assert "--image-device" in live.build_live_command(target, "out", live.LiveOptions(image_device="US_Image"))
    with pytest.raises(StreamError, match="found outgoing nodes: none"):
        live.build_live_command(live.live_target(1, 18944, outgoing=[]), "out")


@pytest.mark.parametrize("kwargs, match", [
    ({"image_device": ""}, "image device name"),
    ({"image_device": "x" * 21}, "1 to 20 bytes"),
    ({"transform_device": "  "}, "transform device name"),
    ({"transform_device": "Image_Reference"}, "must differ"),
    ({"frames": 0}, "frames"),
    ({"frames": 2.5}, "frames"),
    ({"timeout": 0}, "timeout"),
    ({"device": "tpu"}, "device"),
    ({"voxel_size": -1.0}, "voxel_mm"),
    ({"pixel_spacing": (0.1, 0.0)}, "pixel_spacing"),
    ({"sweep_angle": -3.0}, "sweep_angle"),
    ({"sweep_angle": 20.0, "orientation_sensor": "OrientationSensorToTracker"}, "not both"),
])
def test_bad_live_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        live.LiveOptions(**kwargs)


def test_output_folder_is_new_for_each_run(tmp_path):
    first = live.output_folder(tmp_path, stamp="20261215-101500")
    assert first == tmp_path / "live-20261215-101500"
    first.mkdir()
    assert live.output_folder(tmp_path, stamp="20261215-101500") == tmp_path / "live-20261215-101500-2"
    assert live.output_folder(tmp_path).name.startswith("live-")


@pytest.mark.parametrize("event, expected", [
    (ProgressEvent("progress", "live", 57, 57, data={"latency_ms": 21.4}),
     ("live: 57 frames, last pose 21 ms after its image", None)),
    (ProgressEvent("progress", "live", 10, 40), ("live: 10 frames", 25)),
    (ProgressEvent("progress", "live", 40, 40), ("live: 40 frames", None)),
    (ProgressEvent("progress", "infer", 3, 12), ("infer: 3/12", 25)),
])
def test_status_text(event, expected):
    assert live.status_text(event) == expected


def test_latency_reaches_the_event():
    from SlicerDC2Lib.runner import parse_progress_line

    e = parse_progress_line('{"event": "progress", "stage": "live", "done": 5, "total": 5, "latency_ms": 12.5}')
    assert (e.done, e.data) == (5, {"latency_ms": 12.5})


# -- the real dc2 live ------------------------------------------------------------------------------
pyigtl = pytest.importorskip("pyigtl")
from igtl_testlib import server, stream  # noqa: E402

LAUNCHER = """#!{python}
# Like Slicer's PythonSlicer (CTKAppLauncher): runs the real Python as a child, with the same
# stdout/stderr and process group, and dies of a SIGINT itself (no handler).
import signal, subprocess, sys
signal.signal(signal.SIGINT, signal.SIG_DFL)
sys.exit(subprocess.call([{python!r}] + sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def sweep():
    return tracked_sweep(n_frames=36, h=64, w=80)  # a disc moving through textured frames, 0.5 mm pixels


@pytest.fixture(scope="module")
def linear_model(tmp_path_factory):
    from dc2core.estimators import LinearMotion

    return LinearMotion(np.array([0.1, -0.05, 0.4, 0.5, -0.3, 0.2])).save(tmp_path_factory.mktemp("lin") / "lin.json")


def _ijk_to_ras(sx, sy):
    a = np.eye(4, dtype=np.float32)
    a[0, 0], a[1, 1], a[:3, 3] = sx, sy, (5.0, -20.0, 3.0)
    return a


@pytest.fixture(autouse=True)
def _child_sees_this_worktree(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(REPO))


@pytest.mark.skipif(os.name != "posix", reason="the module stops dc2 live with SIGINT (POSIX)")
@pytest.mark.parametrize("launcher", [False, True], ids=["python", "behind-a-launcher"])
def test_stop_mid_stream_writes_outputs_the_module_loads(sweep, linear_model, tmp_path, launcher):
    """A server connector's settings -> the real `dc2 live` child (directly, or behind a launcher like
    PythonSlicer) -> a sweep streamed at 30 frames/s -> Stop mid-stream (SIGINT) -> the outputs are
    written, one TRANSFORM came per frame, and results.py reads them as the module loads them."""
    python = PY
    if launcher:
        python = tmp_path / "PythonSlicer"
        python.write_text(LAUNCHER.format(python=PY))
        python.chmod(0o755)
    out = tmp_path / "live-run"
    options = live.LiveOptions(model=linear_model, timeout=20, device="cpu")
    a = _ijk_to_ras(*sweep.spacing)
    with server() as srv:
        target = live.live_target(live.SERVER, srv.port, name="IGTLConnector", outgoing=["Image_Reference"])
        run = live.start_live(target, out, options, python=python)
        try:
            srv.wait_connected(run.process)
            stopped = []

            def until():
                if not stopped and len(srv.transforms()) >= 12:
                    stopped.append(run.process.request_stop())
                return bool(stopped)

            sent = stream(srv, sweep.frames, [a] * len(sweep.frames), until=until)
            if launcher:  # the launcher dies of the SIGINT at once; dc2 live behind it is still answering, writing
                end = time.monotonic() + 10
                while run.process._proc.poll() is None and time.monotonic() < end:
                    time.sleep(0.01)
                assert run.process._proc.returncode == -signal.SIGINT
                assert run.process.running() and not (out / "report.json").exists()
            events = []
            result = run.process.wait(on_event=events.append, timeout=180)
        finally:
            run.process.cancel()
        received = srv.wait_transforms(result.summary.get("transforms_sent", 0), timeout=3)
    assert stopped == [True] and sent < len(sweep.frames), "the stop came mid-stream"
    assert not run.process.request_stop(), "a second stop does nothing once it has exited"
    assert result.ok, result.error_text() + "\n".join(result.stderr_tail)
    assert result.summary["stopped"] == "signal" and result.summary["reconstructed"]
    assert result.summary["frames"] == result.summary["transforms_sent"] == len(received) >= 12
    assert any("stopped by SIGINT" in m for m in result.messages)
    assert any(e.kind == "progress" and e.stage == "live" for e in events)

    outputs = results.collect_outputs(out)  # what SlicerDC2Logic.finish loads
    n = result.summary["frames"]
    assert outputs.report["command"] == "live" and outputs.report["live"]["stopped"] == "signal"
    assert outputs.report["live"]["server"] == f"127.0.0.1:{srv.port}"
    geometry = results.read_geometry(outputs.volume)
    assert min(geometry.size) >= 1 and np.all(geometry.spacing > 0)
    assert outputs.segmentation is not None
    assert results.read_geometry(outputs.segmentation).same_grid(geometry)
    offline = results.read_trajectory_csv(outputs.trajectory)
    causal = results.read_trajectory_csv(out / "trajectory_live.csv")
    assert offline.shape == causal.shape == (n, 4, 4)
    # both anchored at the first IMAGE's placement (RAS a without its scale), as Slicer showed frame 0
    first = results.poses_lps_to_ras(offline[:1])[0]
    np.testing.assert_allclose(first[:3, 3], a[:3, 3], atol=1e-4)
    np.testing.assert_allclose(results.poses_lps_to_ras(causal[:1])[0], first, atol=1e-4)
    assert "live:" in results.report_text(outputs.report)


def test_no_server_at_the_port_reaches_the_user(linear_model, tmp_path):
    """An active connector that could not listen (its port taken): dc2 live's own error line, nothing written."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "live-run"
    run = live.start_live(live.live_target(1, port), out, live.LiveOptions(model=linear_model, timeout=1))
    result = run.process.wait(timeout=120)
    assert result.returncode == 2 and not result.ok
    assert f"no OpenIGTLink server answered at 127.0.0.1:{port}" in result.error_text()
    assert not out.exists()
    with pytest.raises(ValueError, match="no volume.nii.gz"):
        results.collect_outputs(out)



@pytest.mark.skipif(os.name != "posix", reason="the module stops dc2 live with SIGINT (POSIX)")
def test_a_stop_is_not_lost_when_the_module_runs_with_sigint_ignored(linear_model, tmp_path):
    """Slicer started as a background job of a script ignores SIGINT, and so does every child it
    starts until the child sets its own handler: a stop pressed at once would be lost and dc2
    live would wait out its --timeout. The module sends it again once dc2 live says its handler
    is in place (the "connect" stage), so the run ends at once, nothing written."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "live-run"
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        run = live.start_live(live.live_target(1, port), out, live.LiveOptions(model=linear_model, timeout=60))
    finally:
        signal.signal(signal.SIGINT, before)
    assert run.process.request_stop()
    result = run.process.wait(timeout=90)
    assert not result.ok and not result.cancelled
    assert "stopped before a server answered" in result.error_text(), result.error_text()
    assert not out.exists()


@pytest.mark.skipif(os.name != "posix", reason="the module stops dc2 live with SIGINT (POSIX)")
def test_stop_while_it_starts_says_nothing_was_written(linear_model, tmp_path):
    """Stop pressed at once: SIGINT reaches dc2 live while Python starts (KeyboardInterrupt) or while it
    waits for the server (its own handler); either way one line says so, and nothing is written."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "live-run"
    run = live.start_live(live.live_target(1, port), out, live.LiveOptions(model=linear_model, timeout=30))
    assert run.process.request_stop() and run.process.request_stop()  # the second one sends nothing
    result = run.process.wait(timeout=60)
    assert not result.ok and result.returncode != 0 and not result.cancelled
    assert "nothing written" in result.error_text() and "Traceback" not in result.error_text()
    assert not out.exists()
