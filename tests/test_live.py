"""`dc2 live` as a real subprocess against a real pyigtl OpenIGTLinkServer in the test process
(127.0.0.1 only; every loop bounded in count and time). The server streams small simulated
frames at 30 frames/s; the tests check one TRANSFORM per IMAGE, the pose convention (a pixel of
frame t lands, in Slicer's RAS, where the trajectory puts it), latency, the written outputs, and
each way a stream can go wrong."""
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from dc2core.geometry import params_to_matrix  # noqa: E402
from dc2core.live import LPS_TO_RAS  # noqa: E402
from igtl_testlib import FPS, server, stream  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LINEAR = [0.15, -0.05, 0.4, 0.6, -0.3, 0.2]  # mm, deg per gap


# -- fixtures -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim():
    from dc2core.simulate import simulate_sweep

    return simulate_sweep(7, n_frames=24, height=64, width=80)


@pytest.fixture(scope="module")
def linear_model(tmp_path_factory):
    from dc2core.estimators import LinearMotion

    return LinearMotion(np.array(LINEAR)).save(tmp_path_factory.mktemp("lin") / "linear.json")


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tinymodel import save_tiny_model

    return save_tiny_model(tmp_path_factory.mktemp("model") / "tiny.safetensors", [0.3, 0.3, 0.5, 0.5, 0.3, 0.3])


def placement_matrix(sx, sy, *, t=0):
    """A rotated, offset ijk_to_ras (pixel scale sx, sy); it moves a little with t (as a tracked PLUS would)."""
    r = params_to_matrix([0, 0, 0, 20.0, -35.0, 110.0])[:3, :3]
    a = np.eye(4)
    a[:3, 0], a[:3, 1], a[:3, 2] = r[:, 0] * sx, r[:, 1] * sy, r[:, 2]
    a[:3, 3] = [12.0 + 0.25 * t, -40.0, 7.5 - 0.1 * t]
    return a.astype(np.float32)


def dc2_live(port, out, *args):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_WAIT_POLICY="PASSIVE")
    return subprocess.Popen([sys.executable, "-m", "dc2core", "live", "--port", str(port), "--out", str(out),
                             "--progress-format", "none", *map(str, args)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(proc, timeout=180):
    out, err = proc.communicate(timeout=timeout)
    assert "Traceback" not in err, err
    return proc.returncode, out, err


def read_csv_poses(path):
    return np.loadtxt(path, delimiter=",", skiprows=1)[:, 1:].reshape(-1, 4, 4)


def assert_rigid(m):
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-5)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])


def placement_of(a):
    """Independent of dc2core.live: the image frame -> RAS placement of an ijk_to_ras."""
    a = np.asarray(a, np.float64)
    u, v = a[:3, 0] / np.linalg.norm(a[:3, 0]), a[:3, 1] / np.linalg.norm(a[:3, 1])
    p = np.eye(4)
    p[:3, 0], p[:3, 1], p[:3, 2], p[:3, 3] = u, v, np.cross(u, v), a[:3, 3]
    return p


class _Status(pyigtl.MessageBase):
    """A STATUS message (a type pyigtl does not decode), packed by pyigtl's own header code."""

    def __init__(self):
        super().__init__(device_name="Scanner")
        self._message_type = "STATUS"
        self._valid_message = True

    def _pack_content(self):
        return struct.pack(">H Q 20s", 1, 0, b"OK") + b"\0"


# -- the tests ------------------------------------------------------------------------------------

def test_poses_land_where_the_trajectory_says_and_other_messages_are_ignored(sim, linear_model, tmp_path):
    """Known answer: a constant-motion estimator gives F_t = M^t. Each TRANSFORM, set as the image's
    parent transform the way Slicer applies it, must put pixel (i, j) of frame t at the RAS point of
    LPS_TO_RAS @ trajectory_live[t] @ (j sx, i sy, 0), with frame 0 where its IMAGE placed it."""
    sx, sy, n = 0.9, 1.2, 20
    mats = [placement_matrix(sx, sy, t=k) for k in range(n)]
    other = pyigtl.ImageMessage(np.zeros((1, 16, 16), np.uint8), device_name="Image_Other")

    def extra(k):
        msgs = [pyigtl.TransformMessage(np.eye(4), device_name="ProbeToTracker")]
        if k == 3:
            msgs.append(pyigtl.StringMessage("hello", device_name="Note"))
        if k in (5, 6):
            msgs.append(other)
        if k == 7:
            msgs.append(_Status())
        return msgs

    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], mats, extra=extra)
        tr = srv.wait_transforms(n)
        rc, stdout, err = finish(proc)
    assert rc == 0, err
    assert len(tr) == n
    np.testing.assert_allclose([m.timestamp for m in tr], [1000.0 + k / FPS for k in range(n)], atol=1e-6)
    ignoring = [line for line in err.splitlines() if "ignoring" in line]
    assert len(ignoring) == 4, err  # once per (type, device)
    for what in ("TRANSFORM messages of device 'ProbeToTracker'", "STRING messages of device 'Note'",
                 "IMAGE messages of device 'Image_Other'", "STATUS messages of device 'Scanner'"):
        assert sum(what in line for line in ignoring) == 1, (what, err)

    live = read_csv_poses(out / "trajectory_live.csv")
    step = params_to_matrix(LINEAR)
    p0 = placement_of(mats[0])
    pix = np.array([[0, 0], [63, 0], [0, 79], [63, 79], [30, 41]], float)  # (i, j)
    for t, m in enumerate(tr):
        tm = np.asarray(m.matrix, np.float64)
        assert_rigid(tm)
        np.testing.assert_allclose(live[t], LPS_TO_RAS @ p0 @ np.linalg.matrix_power(step, t), atol=1e-6)
        shown = np.array([tm @ mats[t].astype(np.float64) @ [j, i, 0, 1] for i, j in pix])  # Slicer's display
        meant = np.array([LPS_TO_RAS @ live[t] @ [j * sx, i * sy, 0, 1] for i, j in pix])
        np.testing.assert_allclose(shown, meant, atol=2e-3)
    np.testing.assert_allclose(np.asarray(tr[0].matrix), np.eye(4), atol=1e-6)  # frame 0 stays where it was

    # the offline pass (same constant motion) agrees, in the same world
    np.testing.assert_allclose(read_csv_poses(out / "trajectory.csv"), live, atol=1e-6)
    for f in ("volume.nii.gz", "trajectory.csv", "trajectory.igs.mha", "trajectory_live.csv", "report.json"):
        assert (out / f).is_file(), f
    rep = json.loads((out / "report.json").read_text())
    assert rep["command"] == "live" and rep["frames"] == n and rep["trajectory"] == "estimated"
    assert rep["pixel_spacing_mm"] == pytest.approx([sx, sy], rel=1e-6)
    lv = rep["live"]
    assert lv["frames_received"] == n and lv["transforms_sent"] == n and lv["stopped"] == "frames"
    assert 0 < lv["latency_ms"]["median"] <= lv["latency_ms"]["p95"] <= lv["latency_ms"]["max"]
    assert {"trajectory.csv", "trajectory_live.csv", "trajectory.igs.mha"} <= set(lv["trajectories"])
    assert rep["files"]["trajectory_live_csv"] == "trajectory_live.csv"
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == n and summary["stopped"] == "frames"


def test_network_window_chain_and_server_closing_early(sim, tiny_model, tmp_path):
    """A network of N frames: frames 1..N-2 wait at frame 0's pose, frame N-1 takes the first window's
    motion N-1 times, then one window per frame; the server closes before --frames: outputs written."""
    from dc2core.checkpoint import load_motion_model
    from dc2core.preprocess import apply_preprocess, fit_preprocess
    from dc2core.sweep import Sweep

    n, s = 16, sim.spacing
    a = placement_matrix(*s)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", tiny_model, "--frames", 100, "--device", "cpu", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n)
        tr = srv.wait_transforms(n)
        srv.close()  # the server goes away before the 100 frames asked for
        rc, _, err = finish(proc)
    assert rc == 0, err
    assert len(tr) == n and "closed the connection after 16 frames" in err
    live = read_csv_poses(out / "trajectory_live.csv")
    for m in tr:
        assert_rigid(np.asarray(m.matrix, np.float64))

    model = load_motion_model(tiny_model, device="cpu")
    cfg, big_n = model.config.preprocess, model.n_frames
    pre = apply_preprocess(sim.frames[:n], fit_preprocess(Sweep(sim.frames[:big_n], s), cfg), cfg)
    f = [np.eye(4)] * (big_n - 1)
    for t in range(big_n - 1, n):
        w = params_to_matrix(model.predict(pre[None, None, t - big_n + 1:t + 1])[0])
        f.append(f[-1] @ (np.linalg.matrix_power(w, big_n - 1) if t == big_n - 1 else w))
    np.testing.assert_allclose(live, LPS_TO_RAS @ placement_of(a) @ np.stack(f), atol=1e-4)

    rep = json.loads((out / "report.json").read_text())
    assert rep["live"]["stopped"] == "closed" and rep["live"]["causal_estimator"]["first_estimated_frame"] == 3
    assert rep["segmentation"]["source"] == "predicted" and (out / "segmentation.nii.gz").is_file()
    assert rep["motion_estimator"]["n_frames"] == 4


def test_no_server_clear_error_nothing_written(linear_model, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody listens there
    out = tmp_path / "live"
    rc, _, err = finish(dc2_live(port, out, "--model", linear_model, "--timeout", 1))
    assert rc == 2
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith(f"dc2: error: no OpenIGTLink server answered at 127.0.0.1:{port} within 1 s")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_server_without_images_times_out(linear_model, tmp_path):
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--timeout", 2)
        srv.wait_connected(proc)
        for _ in range(10):
            srv.send(pyigtl.TransformMessage(np.eye(4), device_name="ProbeToTracker"))
            time.sleep(0.05)
        rc, _, err = finish(proc)
    assert rc == 2
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"dc2: error: connected to 127.0.0.1:{srv.port}, but no IMAGE message of device "
                           "'Image_Reference' arrived within 2 s") and "TRANSFORM of 'ProbeToTracker'" in last
    assert not out.exists()


def test_signal_before_any_image_writes_nothing(linear_model, tmp_path):
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--timeout", 20)
        srv.wait_connected(proc)
        proc.send_signal(signal.SIGTERM)
        rc, _, err = finish(proc, timeout=30)
    assert rc == 2
    assert err.strip().splitlines()[-1] == ("dc2: error: stopped by SIGTERM after 0 frames: no IMAGE of device "
                                            "'Image_Reference' arrived, nothing written")
    assert not out.exists()


def _stream_until_it_stops(sim, frames, model, out):
    """Stream ``frames`` to `dc2 live` until it stops by itself: (exit code, stderr, TRANSFORMs sent)."""
    a = placement_matrix(*sim.spacing)
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", model, "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, frames, [a] * len(frames), until=lambda: proc.poll() is not None)
        rc, _, err = finish(proc)
        return rc, err, srv.transforms()


def test_frame_size_change_stops_and_keeps_what_arrived(sim, linear_model, tmp_path):
    frames = list(sim.frames[:8]) + [sim.frames[8, :48]] + list(sim.frames[9:12])
    out = tmp_path / "live"
    rc, err, tr = _stream_until_it_stops(sim, frames, linear_model, out)
    assert rc == 2, err
    errors = [line for line in err.splitlines() if line.startswith("dc2: error:")]
    assert len(errors) == 1 and "IMAGE 8" in errors[0] and "48 x 80" in errors[0] and "64 x 80" in errors[0], err
    assert len(tr) == 8
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 8 and rep["live"]["stopped"] == "error" and rep["live"]["frames_received"] == 8
    assert (out / "volume.nii.gz").is_file() and len(read_csv_poses(out / "trajectory_live.csv")) == 8


def test_a_float_image_with_nan_pixels_stops_and_keeps_what_arrived(sim, linear_model, tmp_path):
    frames = [f.astype(np.float32) for f in sim.frames[:12]]
    frames[9] = frames[9].copy()
    frames[9][5, 5] = np.nan
    out = tmp_path / "live"
    rc, err, _ = _stream_until_it_stops(sim, frames, linear_model, out)
    assert rc == 2, err
    errors = [line for line in err.splitlines() if line.startswith("dc2: error:")]
    assert len(errors) == 1 and "NaN or infinite pixels: stopped after 9 frames" in errors[0], err
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 9 and (out / "volume.nii.gz").is_file()


def test_too_few_frames_for_the_network_keeps_the_frames(sim, tiny_model, tmp_path):
    a = placement_matrix(*sim.spacing)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", tiny_model, "--device", "cpu", "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:2], [a] * 2)
        srv.wait_transforms(2)
        srv.close()
        rc, _, err = finish(proc)
    assert rc == 2
    assert "needs at least 4 frames" in err and "received.igs.mha" in err
    from dc2core.io import read_sweep

    kept = read_sweep(out / "received.igs.mha", masks=None)
    np.testing.assert_array_equal(kept.frames, sim.frames[:2])
    rep = json.loads((out / "report.json").read_text())
    assert rep["reconstruction"] is None and rep["live"]["frames_received"] == 2


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_and_writes(sim, linear_model, tmp_path, sig):
    a = placement_matrix(*sim.spacing)
    frames = np.concatenate([sim.frames, sim.frames[::-1]] * 3)[:120]  # bounded: 4 s at 30 frames/s
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        signalled = []

        def until():
            if not signalled and len(srv.transforms()) >= 10:
                proc.send_signal(sig)
                signalled.append(True)
            return bool(signalled)

        stream(srv, frames, [a] * len(frames), until=until)
        rc, stdout, err = finish(proc)
        rep = json.loads((out / "report.json").read_text())
        tr = srv.wait_transforms(rep["live"]["transforms_sent"], timeout=3)
    assert rc == 0, err
    assert signalled and f"stopped by {sig.name}" in err
    assert rep["live"]["stopped"] == "signal" and rep["frames"] == rep["live"]["frames_received"] >= 10
    assert len(tr) == rep["live"]["transforms_sent"] == rep["frames"]
    assert (out / "volume.nii.gz").is_file()


@pytest.mark.slow
def test_registered_network_takes_in_plane_motion_from_registration(sim, tiny_model, tmp_path):
    """A registered estimator of a network (the default's kind): the network's window motion with
    each gap's in-plane motion from registering the new frame to the previous one, in the stream."""
    from dc2core.checkpoint import load_motion_model
    from dc2core.estimators.registered import INPLANE
    from dc2core.estimators.registration import register_sweep
    from dc2core.field import detect_field
    from dc2core.preprocess import apply_preprocess, fit_preprocess
    from dc2core.sweep import Sweep

    spec = tmp_path / "registered.json"
    spec.write_text(json.dumps({"kind": "registered", "base": str(tiny_model)}))
    n, s = 14, sim.spacing
    a = placement_matrix(*s)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", spec, "--frames", n, "--device", "cpu", "--timeout", 20,
                        "--no-segmentation")
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n)
        srv.wait_transforms(n)
        rc, _, err = finish(proc)
    assert rc == 0, err
    live = read_csv_poses(out / "trajectory_live.csv")
    model = load_motion_model(tiny_model, device="cpu")
    cfg, big_n = model.config.preprocess, model.n_frames
    pre = apply_preprocess(sim.frames[:n], fit_preprocess(Sweep(sim.frames[:big_n], s), cfg), cfg)
    reg = register_sweep(sim.frames[:n], s, detect_field(sim.frames[:big_n]))["params"]
    chains = {}
    for inplane in ("registration", "network"):
        f = [np.eye(4)] * (big_n - 1)
        for t in range(big_n - 1, n):
            p = model.predict(pre[None, None, t - big_n + 1:t + 1])[0].astype(np.float64)
            if inplane == "registration":
                p[INPLANE] = reg[:big_n - 1].mean(0) if t == big_n - 1 else reg[t - 1]
            w = params_to_matrix(p)
            f.append(f[-1] @ (np.linalg.matrix_power(w, big_n - 1) if t == big_n - 1 else w))
        chains[inplane] = LPS_TO_RAS @ placement_of(a) @ np.stack(f)
    # within the registration's run-to-run noise (threaded OpenCV sums), far from the network's own
    np.testing.assert_allclose(live, chains["registration"], atol=5e-3)
    assert np.abs(live - chains["network"]).max() > 0.05
    rep = json.loads((out / "report.json").read_text())
    assert rep["live"]["causal_estimator"]["inplane"] == "registration"
    assert rep["motion_estimator"]["kind"] == "registered"


def test_full_size_frames_at_30_fps_get_a_transform_each_and_their_latency(sim, tmp_path):
    """480 x 640 frames at 30 frames/s with the bundled model (the simulated sweep upsampled: the
    network sees the same fan, the transfer and preprocessing are those of full-size frames): one
    TRANSFORM per IMAGE and the latency figures in report.json. The latency target (median <= 100 ms)
    is a benchmark's: ``python -m benchmarks.run --only bench_live`` (docs/benchmarks.md)."""
    import cv2

    big = np.stack([cv2.resize(f, (640, 480), interpolation=cv2.INTER_LINEAR) for f in sim.frames])
    frames = np.concatenate([big, big[::-1], big])[:60]
    scale = sim.spacing[0] * 80 / 640
    a = placement_matrix(scale, scale)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--frames", len(frames), "--no-segmentation", "--voxel-size", 1.0,
                        "--device", "cpu", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, frames, [a] * len(frames))
        tr = srv.wait_transforms(len(frames))
        rc, _, err = finish(proc)
    assert rc == 0, err
    lv = json.loads((out / "report.json").read_text())["live"]
    print(f"\nlive latency, bundled model, 480x640 at 30 frames/s: median {lv['latency_ms']['median']:.1f} ms, "
          f"p95 {lv['latency_ms']['p95']:.1f} ms, max {lv['latency_ms']['max']:.1f} ms, "
          f"arrivals {lv['arrival_rate_hz']:.1f} Hz, {len(tr)} TRANSFORMs")
    assert len(tr) == len(frames)
    lat = lv["latency_ms"]
    assert 0 < lat["compute_median"] and 0 < lat["median"] <= lat["p95"] <= lat["max"] < 20_000


# -- --calibration, --pixel-spacing, --plus-settings ------------------------------------------------

def _calibration_xml(path, m, volume_reconstruction=""):
    """A PLUS device set holding Image->Probe ``m`` (pixels -> probe mm), as fCal writes it."""
    numbers = " ".join(repr(float(v)) for v in np.asarray(m).ravel())
    path.write_text(f'<PlusConfiguration version="2.1">\n  <CoordinateDefinitions>\n'
                    f'    <Transform From="Image" To="Probe" Matrix="{numbers}" Error="0.4" />\n'
                    f'  </CoordinateDefinitions>\n  {volume_reconstruction}\n</PlusConfiguration>\n')
    return path


def _sheared(sx, sy):
    """A non-rigid pixel -> probe calibration: rows 89 deg from the columns (a 1-degree shear)."""
    r = params_to_matrix([3.0, -2.0, 10.0, 15.0, 40.0, -25.0])
    c = np.eye(4)
    a = np.radians(1.0)
    c[:3, 0] = r[:3, :3] @ [sx, 0, 0]
    c[:3, 1] = r[:3, :3] @ [sy * np.sin(a), sy * np.cos(a), 0]
    c[:3, 2] = r[:3, :3] @ [0, 0, 1]
    c[:3, 3] = r[:3, 3]
    return c


def test_calibration_gives_the_spacing_of_a_placeholder_stream(sim, linear_model, tmp_path):
    """PLUS Server's 1 1 1 placeholder in every IMAGE matrix, and the user's device set (a non-rigid
    Image->Probe and a VolumeReconstruction): the spacing is the calibration's column norms, the
    TRANSFORMs put each pixel where the calibration does (up to the stream's rigid placement), and
    the report records the calibration as `dc2 reconstruct --calibration` does."""
    from dc2core.io import read_calibration, read_sweep

    sx, sy, n = 0.6, 0.5, 12
    cal_m = _sheared(sx, sy)
    xml = _calibration_xml(tmp_path / "devset.xml", cal_m, '<VolumeReconstruction OutputSpacing="0.8 0.8 0.8" '
                                                          'Interpolation="LINEAR" CompoundingMode="MEAN" />')
    mats = [placement_matrix(1.0, 1.0, t=k) for k in range(n)]  # the placeholder: 1 mm per pixel
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--calibration", xml, "--plus-settings", xml)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], mats)
        tr = srv.wait_transforms(n)
        rc, _, err = finish(proc)
    assert rc == 0, err
    assert len(tr) == n
    warning = [line for line in err.splitlines() if "warning:" in line]
    assert len(warning) == 1 and "1 x 1 mm (a placeholder)" in warning[0] and f"calibration {xml}" in warning[0] \
        and "0.6 x 0.5 mm" in warning[0], err

    # Known answer, independent of dc2core: frame 0's pixels, as Slicer shows them under the TRANSFORM,
    # are the calibration's pixels moved rigidly (same distances), pixel (0, 0) where the IMAGE put it;
    # frame t is frame 0 moved by the estimated motion (F_t = step^t) in frame 0's placement.
    pix = np.array([[0, 0], [63, 0], [0, 79], [63, 79], [30, 41]], float)  # (i, j)
    ijk = np.array([[j, i, 0, 1] for i, j in pix])
    shown = [np.array([np.asarray(m.matrix, np.float64) @ mats[t].astype(np.float64) @ q for q in ijk])[:, :3]
             for t, m in enumerate(tr)]
    probe = (ijk @ cal_m.T)[:, :3]
    dist = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(dist(shown[0]), dist(probe), atol=1e-3)
    assert np.abs(dist(probe) - dist(ijk[:, :3] * [sx, sy, 1])).max() > 0.1  # the shear matters here
    np.testing.assert_allclose(shown[0][0], mats[0][:3, 3], atol=1e-4)
    p0, step = placement_of(mats[0]), params_to_matrix(LINEAR)
    for t in range(n):
        move = p0 @ np.linalg.matrix_power(step, t) @ np.linalg.inv(p0)
        np.testing.assert_allclose(shown[t], shown[0] @ move[:3, :3].T + move[:3, 3], atol=2e-3)

    # the written trajectory with the calibration's residual gives the same points (what the volume uses)
    cal = read_calibration(xml)
    live = read_csv_poses(out / "trajectory_live.csv")
    for t in (0, n - 1):
        meant = np.array([LPS_TO_RAS @ live[t] @ cal.image_affine @ [j * sx, i * sy, 0, 1] for i, j in pix])[:, :3]
        np.testing.assert_allclose(shown[t], meant, atol=2e-3)

    rep = json.loads((out / "report.json").read_text())
    assert rep["pixel_spacing_mm"] == pytest.approx([np.linalg.norm(cal_m[:3, 0]), np.linalg.norm(cal_m[:3, 1])])
    assert rep["calibration"] == json.loads(json.dumps(cal.summary((64, 80))))  # as dc2 reconstruct writes it
    assert rep["calibration"]["source"] == str(xml) and rep["calibration"]["rigid"] is False
    assert rep["calibration"]["max_corner_displacement_mm"] > 0.1
    assert warning[0].removeprefix("dc2: warning: ") in rep["warnings"]
    assert rep["live"]["pixel_spacing_source"] == "calibration"
    assert rep["live"]["image_matrix_spacing_mm"] == pytest.approx([1.0, 1.0])
    assert rep["volume"]["spacing_mm"] == pytest.approx([0.8] * 3) and rep["compounding"]["interpolation"] == "linear"
    kept = read_sweep(out / "trajectory.igs.mha", masks=None)
    assert kept.spacing == pytest.approx((sx, sy), rel=1e-5)
    np.testing.assert_allclose(kept.image_affine, cal.image_affine, atol=1e-5)


def test_placeholder_stream_is_refused_without_a_spacing_then_runs_with_pixel_spacing(sim, linear_model, tmp_path):
    """Without --calibration / --pixel-spacing a 1 1 1 stream is refused at its first IMAGE with the
    line every command gives for a placeholder (nothing written); --pixel-spacing makes it run."""
    from dc2core.errors import SweepError
    from dc2core.io import require_metric_spacing
    from dc2core.sweep import Sweep

    mats = [placement_matrix(1.0, 1.0)] * 12
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:12], mats, until=lambda: proc.poll() is not None)
        rc, _, err = finish(proc)
        assert srv.transforms() == []
    src = f"openigtlink://127.0.0.1:{srv.port}/Image_Reference"
    with pytest.raises(SweepError) as offline:  # the offline refusal of the same sweep
        require_metric_spacing(Sweep(sim.frames[:1], (1.0, 1.0), meta={
            "source": src, "spacing_placeholder": True, "spacing_source": "the IMAGE matrix of 'Image_Reference'"}))
    assert rc == 2
    errors = [line for line in err.splitlines() if line.startswith("dc2: error:")]
    assert errors == [f"dc2: error: {offline.value}"] == err.strip().splitlines()[-1:], err
    assert "pass --pixel-spacing SX SY (mm) or --calibration FILE" in err and "imaging depth 64 mm" in err
    assert not out.exists()

    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--no-segmentation", "--timeout", 20, "--frames", 8,
                        "--pixel-spacing", 0.7, 0.45)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:8], mats[:8])
        rc, _, err = finish(proc)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["pixel_spacing_mm"] == pytest.approx([0.7, 0.45]) and rep["calibration"] is None
    assert rep["live"]["pixel_spacing_source"] == "spacing=" and "--pixel-spacing gives 0.7 x 0.45 mm" in err


@pytest.mark.parametrize("flag, text, words", [
    ("--calibration", None, "calibration file not found"),
    ("--calibration", "1 0 0\n0 1 0\n", "expected a 4x4 matrix"),
    ("--calibration", '<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Reference" '
                      'Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1" /></CoordinateDefinitions></PlusConfiguration>',
     "no ImageToProbe transform"),
    ("--plus-settings", "<PlusConfiguration />", "no <VolumeReconstruction> element"),
])
def test_bad_calibration_refused_before_connecting(linear_model, tmp_path, flag, text, words):
    """Nobody listens on the port: the error is the file's (read before connecting), not the server's."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bad = tmp_path / "devset.xml"
    if text is not None:
        bad.write_text(text)
    out = tmp_path / "live"
    rc, _, err = finish(dc2_live(port, out, "--model", linear_model, "--timeout", 1, flag, bad))
    assert rc == 2
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith(f"dc2: error: {bad}: ") and words in err and "OpenIGTLink" not in err, err
    assert not out.exists() and sorted(tmp_path.iterdir()) == ([bad] if text is not None else [])


def test_reference_is_refused_by_the_python_api(tmp_path):
    from dc2core.errors import DC2Error
    from dc2core.live import run_live
    from dc2core.options import Options

    with pytest.raises(DC2Error, match="live stream has none"):
        run_live(Options(reference="Tracker"), out_dir=tmp_path / "live", port=1, timeout=0.1)
    assert list(tmp_path.iterdir()) == []


# -- intensities: 16-bit and colour IMAGEs -----------------------------------------------------------

def _run_stream(srv_frames, mats, out, model, *args):
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", model, "--frames", len(srv_frames), "--device", "cpu",
                        "--no-segmentation", "--timeout", 20, *args)
        srv.wait_connected(proc)
        stream(srv, srv_frames, mats)
        tr = srv.wait_transforms(len(srv_frames))
        rc, _, err = finish(proc)
    assert rc == 0, err
    assert len(tr) == len(srv_frames)
    return json.loads((out / "report.json").read_text()), err


def test_a_16_bit_stream_gives_the_8_bit_streams_poses_and_outputs(sim, tiny_model, tmp_path):
    """8-bit frames sent as uint16 on the full 16-bit scale (x 257, 255 -> 65535): the live poses (a
    network, which sees the intensities), the offline trajectory and the volume equal the 8-bit
    stream's within rounding; a warning says what was done, once, and report.json's ``intensity``
    is what reading the received frames from a file gives (to_bmode_scale, as dc2 reconstruct)."""
    from dc2core.io import read_sweep, write_plus_metafile
    from dc2core.io.itk import read_image
    from dc2core.sweep import Sweep

    n = 12
    mats = [placement_matrix(*sim.spacing, t=k) for k in range(n)]
    u8 = sim.frames[:n]
    u16 = u8.astype(np.uint16) * 257
    rep8, err8 = _run_stream(u8, mats, tmp_path / "u8", tiny_model)
    rep16, err16 = _run_stream(u16, mats, tmp_path / "u16", tiny_model)
    for f in ("trajectory_live.csv", "trajectory.csv"):
        np.testing.assert_allclose(read_csv_poses(tmp_path / "u16" / f), read_csv_poses(tmp_path / "u8" / f),
                                   atol=1e-4, err_msg=f)
    v8, v16 = (read_image(tmp_path / d / "volume.nii.gz")[0] for d in ("u8", "u16"))
    assert v8.shape == v16.shape
    np.testing.assert_allclose(np.asarray(v16, np.float64), np.asarray(v8, np.float64), atol=1.0)
    assert np.mean(np.asarray(v16) != np.asarray(v8)) < 1e-3  # equal but for a rounding flip
    kept = read_sweep(tmp_path / "u16" / "trajectory.igs.mha", masks=None)  # as dc2 reconstruct writes it
    np.testing.assert_allclose(kept.frames, u8, atol=1e-3)
    assert "warning:" not in err8 and rep8["intensity"] is None and rep8["live"]["intensity"] is None

    warning = [line for line in err16.splitlines() if "warning:" in line]
    assert len(warning) == 1, err16
    assert "uint16" in warning[0] and "0..65535 scale (16-bit)" in warning[0] and "0..255" in warning[0]
    assert warning[0].removeprefix("dc2: warning: ") in rep16["warnings"]
    lv = rep16["live"]["intensity"]
    assert lv["dtype"] == "uint16" and lv["fixed_at_image"] == 0 and lv["full_scale"] == [0.0, 65535.0]
    assert lv["clipped_images"] == 0

    # the offline pass reads the received sweep as every reader reads a file of it
    recording = tmp_path / "recording.igs.mha"
    write_plus_metafile(Sweep(u16.astype(np.float32), sim.spacing, poses=np.stack([np.eye(4)] * n)), recording)
    assert rep16["intensity"] == json.loads(json.dumps(read_sweep(recording, masks=None).meta["intensity"]))
    assert rep16["intensity"]["full_scale"] == [0.0, 65535.0]
    assert any("0..255 B-mode scale" in w for w in rep16["warnings"])



def test_stream_scale_fixed_at_the_first_non_uniform_image():
    """The live map of a 12-bit stream (values 0..4095 in uint16): fixed by to_bmode_scale's rule at
    the first IMAGE that is not blank, later values above it clipped and said once; 8-bit frames
    pass untouched; normalised floats x 255."""
    from dc2core.io.read import bmode_scale_rule, to_bmode_scale
    from dc2core.live_input import StreamScale
    from dc2core.sweep import Sweep

    u8 = np.arange(20, dtype=np.uint8).reshape(4, 5)
    eight = StreamScale("Image_Reference")
    assert eight.map(u8, 0, np.uint8) is u8 and eight.info is None and eight.warnings == []

    said = []
    s = StreamScale("Image_Reference")
    blank = np.zeros((4, 5), np.float32)
    np.testing.assert_array_equal(s.map(blank, 0, np.uint16, said.append), blank)
    assert s.info is None and said == []  # a blank frame does not fix the scale
    f1 = np.linspace(0, 3000, 20, dtype=np.float32).reshape(4, 5).round()
    np.testing.assert_allclose(s.map(f1, 1, np.uint16, said.append), f1 * 255 / 4095, rtol=1e-6)
    assert s.info["fixed_at_image"] == 1 and s.info["full_scale"] == [0.0, 4095.0]
    assert len(said) == 1 and "0..4095 scale (12-bit)" in said[0] and "IMAGE 1" in said[0]
    # the same rule as a file's (to_bmode_scale of a sweep of that frame)
    assert bmode_scale_rule(f1)[2:4] == tuple(to_bmode_scale(Sweep(f1[None], (1, 1))).meta["intensity"]["full_scale"])
    hot = f1 * 2  # up to 6000: beyond 12 bits
    out = s.map(hot, 2, np.uint16, said.append)
    assert out.max() == 255.0 and out.dtype == np.float32
    np.testing.assert_allclose(out, np.minimum(hot * 255 / 4095, 255), rtol=1e-6)
    s.map(hot, 3, np.uint16, said.append)
    assert len(said) == 2 and "IMAGE 2" in said[1] and "clipped" in said[1] and s.info["clipped_images"] == 2
    assert s.warnings == said

    unit = StreamScale("Image_Reference")
    g = np.linspace(0, 0.8, 20, dtype=np.float32).reshape(4, 5)
    np.testing.assert_allclose(unit.map(g, 0, np.float32), g * 255, rtol=1e-6)
    assert unit.info["full_scale"] == [0.0, 1.0]
    plain = StreamScale("Image_Reference")  # floats already on 0..255: as they are, nothing said
    h = np.linspace(0, 200, 20, dtype=np.float32).reshape(4, 5)
    np.testing.assert_array_equal(plain.map(h, 0, np.float32), h)
    assert plain.warnings == [] and plain.info["scale"] == 1.0


def test_colour_images_become_grey_by_the_file_readers_luma(sim, linear_model, tmp_path):
    """RGB IMAGEs (R != G != B) are made grey by BT.601 luma, as a folder of the same RGB images is
    read (and as every file reader does), not by the plain mean of R, G, B."""
    import cv2

    from dc2core.io import read_sweep

    n = 8
    f = sim.frames[:n].astype(np.float64)
    rgb = np.stack([f * 0.5, f * 0.25, f], -1).astype(np.uint8)  # luma 0.41 f, the mean 0.58 f, BGR's 0.50 f
    mats = [placement_matrix(*sim.spacing)] * n
    out = tmp_path / "rgb"
    _run_stream(rgb, mats, out, linear_model)
    live = read_sweep(out / "trajectory.igs.mha", masks=None).frames
    luma = np.clip(np.rint(rgb.astype(np.float64) @ [0.299, 0.587, 0.114]), 0, 255).astype(np.uint8)
    assert live.dtype == np.uint8
    np.testing.assert_array_equal(live, luma)
    folder = tmp_path / "png"
    folder.mkdir()
    for k, im in enumerate(rgb):
        assert cv2.imwrite(str(folder / f"frame{k}.png"), np.ascontiguousarray(im[..., ::-1]))  # OpenCV: BGR
    np.testing.assert_array_equal(read_sweep(folder, spacing=sim.spacing, masks=None).frames, live)
    mean = np.rint(rgb.astype(np.float64).mean(-1))
    assert np.abs(live - mean).max() > 20  # the plain mean differs


# -- an orientation sensor on the probe (--orientation-sensor, --sweep-angle) -------------------------

def _sensor_matrix(deg, mount, earth):
    """An IMU's reading, sensor -> earth, for a probe tilted ``deg`` about its lateral axis: ``earth @
    R_image @ mount.T`` (``mount``: image -> sensor on the probe; neither is known to dc2)."""
    m = np.eye(4)
    m[:3, :3] = earth @ params_to_matrix([0, 0, 0, deg, 0, 0])[:3, :3] @ mount.T
    return m.astype(np.float32)


def _offline_angle(out):
    from dc2core.geometry import rotation_angle_deg

    poses = read_csv_poses(out / "trajectory.csv")
    return rotation_angle_deg(poses[0][:3, :3].T @ poses[-1][:3, :3])


@pytest.mark.parametrize("stamped", [True, False], ids=["same-timestamps", "no-timestamps"])
def test_orientation_sensor_stream_gives_the_sweep_angle(sim, linear_model, tmp_path, stamped):
    """The IMU's TRANSFORMs (stamped with their IMAGE's time, as PLUS Server sends them, or unstamped:
    paired by arrival) give the angle between the first and last frames whatever its mount, and the
    offline trajectory turns by exactly that; the live poses turn as far as the sensor has so far (the
    linear model's tilt scaled), within the frame a reading may lag its IMAGE."""
    n, total = 20, 23.0
    mount = params_to_matrix([0, 0, 0, 30.0, -70.0, 15.0])[:3, :3]
    earth = params_to_matrix([0, 0, 0, -5.0, 12.0, 160.0])[:3, :3]
    a = placement_matrix(*sim.spacing)

    def extra(k):
        return [pyigtl.TransformMessage(_sensor_matrix(total * k / (n - 1), mount, earth),
                                        timestamp=1000.0 + k / FPS if stamped else 0.0,
                                        device_name="OrientationSensorToTracker")]

    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--orientation-sensor", "OrientationSensorToTrackerTransform")
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n, extra=extra)
        rc, _, err = finish(proc)
    assert rc == 0, err
    assert "ignoring" not in err  # the sensor's TRANSFORMs are taken, not ignored
    rep = json.loads((out / "report.json").read_text())
    given = rep["sweep_angle_given"]
    assert given["source"].startswith("orientation sensor OrientationSensorToTracker")
    sensor = rep["live"]["orientation_sensor"]
    assert sensor["device"] == "OrientationSensorToTracker" and sensor["readings"] == n
    assert sensor["paired_by"] == ("timestamp" if stamped else "arrival")
    if stamped:  # every frame has its own reading, the last one included (drained after --frames)
        from dc2core.geometry import rotation_angle_deg

        own = rotation_angle_deg(np.linalg.matrix_power(params_to_matrix(LINEAR), n - 1)[:3, :3])
        assert given["estimated_deg"] == pytest.approx(own, abs=1e-3)  # the images' angle (13.3 deg), replaced
        assert sensor["frames_with_reading"] == n
        assert given["deg"] == pytest.approx(total, abs=1e-3)
        assert _offline_angle(out) == pytest.approx(total, abs=1e-2)
    else:  # by arrival a frame's reading comes just after it: the one before and after are interpolated
        assert sensor["frames_with_reading"] >= n - 2
        assert given["deg"] == pytest.approx(total, abs=2 * total / (n - 1))
    from dc2core.geometry import rotation_angle_deg

    live = read_csv_poses(out / "trajectory_live.csv")
    step = total / (n - 1)
    turned = [rotation_angle_deg(live[0][:3, :3].T @ p[:3, :3]) for p in live]
    assert turned[-1] == pytest.approx(total, abs=1.5 * step)  # not the images' 13.3 deg
    assert turned[n // 2] == pytest.approx(total / 2, abs=1.5 * step)  # as far as the sensor had turned then
    causal = sensor["causal"]
    assert causal["frames_scaled"] >= n - 8 and causal["tilt_scale_last"] > 1.5


def test_live_poses_without_a_sensor_are_the_images_own(sim, linear_model, tmp_path):
    """Without --orientation-sensor nothing is scaled: the live poses are the estimate's chain."""
    n = 12
    a = placement_matrix(*sim.spacing)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n)
        rc, _, err = finish(proc)
    assert rc == 0, err
    live = read_csv_poses(out / "trajectory_live.csv")
    np.testing.assert_allclose(live[-1], LPS_TO_RAS @ placement_of(a) @ np.linalg.matrix_power(
        params_to_matrix(LINEAR), n - 1), atol=1e-5)
    assert "orientation_sensor" not in json.loads((out / "report.json").read_text())["live"]


def _sensor_stream(srv, proc, sim, n, extra):
    srv.wait_connected(proc)
    stream(srv, sim.frames[:n], [placement_matrix(*sim.spacing)] * n, extra=extra)
    return finish(proc)


def test_bad_and_repeated_sensor_readings_are_left_out_and_said(sim, linear_model, tmp_path):
    """A NaN, an infinite (NumPy's SVD of it would never return) and a mirrored reading are left out
    before pairing, a reading sent twice keeps the timestamp pairing, a transform of another device
    whose cut name is the same but whose OpenIGTLink 3 metadata names it otherwise is not taken; the
    angle stays the sensor's (the frames of the bad readings are interpolated)."""
    n, total = 20, 23.0
    mount = params_to_matrix([0, 0, 0, 30.0, -70.0, 15.0])[:3, :3]
    earth = np.eye(3)

    def extra(k):
        m = _sensor_matrix(total * k / (n - 1), mount, earth)
        if k == 4:
            m[0, 0] = np.nan
        elif k == 8:
            m[1, 2] = np.inf
        elif k == 12:
            m[:3, 0] *= -1
        msgs = [pyigtl.TransformMessage(m, timestamp=1000.0 + k / FPS, device_name="OrientationSensorToTracker")]
        if k == 9:  # sent again
            msgs.append(msgs[0])
        other = pyigtl.TransformMessage(np.eye(4, dtype=np.float32), timestamp=1000.0 + k / FPS,
                                        device_name="OrientationSensorToTrackerB")
        other.header_version, other.metadata = 2, {"IGTL_DEVICE_NAME": "OrientationSensorToTrackerB"}
        return msgs + [other]

    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--orientation-sensor", "OrientationSensorToTracker")
        rc, _, err = _sensor_stream(srv, proc, sim, n, extra)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    said = [w for w in rep["warnings"] if w.startswith("orientation sensor")]
    assert said == ["orientation sensor 'OrientationSensorToTracker': 3 of its 21 readings are not rotations "
                    "(2 non-finite values, 1 mirrored): left out",
                    "orientation sensor 'OrientationSensorToTracker': 1 of its readings repeat another's timestamp: "
                    "the first of each kept"], rep["warnings"]
    assert all(f"warning: {w}" in err for w in said)
    sensor = rep["live"]["orientation_sensor"]
    assert (sensor["readings"], sensor["paired_by"], sensor["frames_with_reading"]) == (21, "timestamp", n)
    assert rep["sweep_angle_given"]["deg"] == pytest.approx(total, abs=1e-3)
    assert "ignoring TRANSFORM messages of device 'OrientationSensorToT'" in err  # the other device's


def test_a_sensor_that_stops_early_fails_the_offline_pass_and_its_readings_are_kept(sim, linear_model, tmp_path):
    from dc2core.io import read_sweep

    n, name = 16, "OrientationSensorToTracker"
    mount = params_to_matrix([0, 0, 0, 10.0, 20.0, -40.0])[:3, :3]

    def extra(k):
        return [] if k >= 8 else [pyigtl.TransformMessage(_sensor_matrix(1.5 * k, mount, np.eye(3)),
                                                          timestamp=1000.0 + k / FPS, device_name=name)]

    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--orientation-sensor", name)
        rc, _, err = _sensor_stream(srv, proc, sim, n, extra)
    assert rc == 2 and "its valid readings span frames 0-7 of 0-15" in err.strip().splitlines()[-1], err
    assert not (out / "volume.nii.gz").exists() and not (out / "offline").exists()
    rep = json.loads((out / "report.json").read_text())
    assert "readings of OrientationSensorToTracker" in rep["live"]["trajectories"]["received.igs.mha"]
    o = read_sweep(out / "received.igs.mha", masks=None, orientation_sensor=name).meta["orientation_sensor"]
    assert o["ok"].tolist() == [k < 8 for k in range(n)]  # the frames without a reading: INVALID
    from dc2core.geometry import rotation_angle_deg

    got = [rotation_angle_deg(o["rotations"][0].T @ o["rotations"][k]) for k in range(8)]
    np.testing.assert_allclose(got, 1.5 * np.arange(8), atol=1e-3)  # each frame its own reading, by timestamp
    assert rep["live"]["orientation_sensor"]["paired_by"] == "timestamp"


def test_sweep_angle_given_to_a_stream(sim, linear_model, tmp_path):
    n = 12
    a = placement_matrix(*sim.spacing)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--sweep-angle", 15)
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n)
        rc, _, err = finish(proc)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["sweep_angle_given"]["deg"] == 15 and rep["sweep_angle_given"]["source"].startswith("given (--sweep-angle")
    assert _offline_angle(out) == pytest.approx(15, abs=1e-2)


def test_orientation_sensor_that_never_sends_keeps_the_frames(sim, linear_model, tmp_path):
    n = 10
    a = placement_matrix(*sim.spacing)
    out = tmp_path / "live"
    with server() as srv:
        proc = dc2_live(srv.port, out, "--model", linear_model, "--frames", n, "--no-segmentation", "--timeout", 20,
                        "--orientation-sensor", "OrientationSensorToTracker")
        srv.wait_connected(proc)
        stream(srv, sim.frames[:n], [a] * n,
               extra=lambda k: [pyigtl.TransformMessage(np.eye(4), device_name="ProbeToTracker")])
        rc, _, err = finish(proc)
    assert rc == 2
    last = err.strip().splitlines()[-1]
    assert "orientation sensor 'OrientationSensorToTracker': no TRANSFORM message of device" in last, err
    assert "TRANSFORM devices received: ProbeToTracker" in last and "--sweep-angle" in last
    assert (out / "received.igs.mha").is_file() and not (out / "volume.nii.gz").exists()
    rep = json.loads((out / "report.json").read_text())
    assert rep["live"]["orientation_sensor"] == {"device": "OrientationSensorToTracker", "readings": 0, "causal": {
        "frames_scaled": 0, "tilt_scale_last": 1.0, "frames_without_reading": 10, "readings_left_out": 0}}  # the live poses: the images


def test_sweep_angle_and_orientation_sensor_together_refused_before_connecting(linear_model, tmp_path):
    out = tmp_path / "live"
    proc = dc2_live(1, out, "--model", linear_model, "--sweep-angle", 20, "--orientation-sensor", "X")
    rc, _, err = finish(proc, timeout=60)
    assert rc == 2 and "not both" in err.strip().splitlines()[-1]
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--image-device", "--transform-device"])
def test_device_names_longer_than_openigtlink_holds_are_refused(linear_model, tmp_path, flag):
    out = tmp_path / "live"
    rc, _, err = finish(dc2_live(1, out, "--model", linear_model, flag, "Image_" + "x" * 15), timeout=60)
    assert rc == 2 and "an OpenIGTLink device name holds 1 to 20 bytes" in err.strip().splitlines()[-1]
    assert not out.exists()
