"""An orientation sensor (an IMU) on the probe, as PLUS records one (``OrientationSensorToTracker``
per frame): the angle it turned from the first to the last frame is the sweep angle, whatever way
it is mounted on the probe (``--orientation-sensor NAME``)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.errors import FileFormatError, SweepError
from dc2core.geometry import rotation_angle_deg
from dc2core.io import read_sweep
from dc2core.pipeline import sensor_sweep_angle
from dc2core.report import sweep_angle_deg
from dc2core.simulate.case import simulate_sweep
from dc2core.simulate.imu import rotation_about
from mhafactory import make_mha, mat_str, plus_fields

NAME = "OrientationSensorToTracker"


@pytest.fixture(scope="module")
def sweep():
    return simulate_sweep(4, n_frames=14, height=80, width=100)


def write_with_sensor(path, s, *, status=None, mirror=False, corrupt=None):
    """The sweep as a PLUS recording with its tracking (ImageToReference) and an IMU whose readings are
    its own earth frame E from the sensor: ``E R_image(t) M^T``, M an arbitrary mount (the sensor
    sits askew on the probe, nobody calibrated it)."""
    mount = rotation_about([0.3, -1.0, 0.4], 37.0)
    earth = rotation_about([1.0, 0.2, -0.5], 71.0)
    fields = plus_fields(s.poses, s.spacing)
    for k, (ff, pose) in enumerate(zip(fields, s.poses)):
        m = np.eye(4)
        m[:3, :3] = earth @ pose[:3, :3] @ mount.T
        if mirror and k == 3:
            m[:3, 0] *= -1
        if corrupt is not None and k == 3:
            m[1, 1] = corrupt
        ff[f"{NAME}Transform"] = mat_str(m)
        ff[f"{NAME}TransformStatus"] = (status or {}).get(k, "OK")
    return make_mha(path, s.frames, fields)


def test_the_sensor_gives_the_true_sweep_angle_whatever_its_mount(tmp_path, sweep):
    true = sweep_angle_deg(sweep.poses)
    assert true > 3.0  # a sweep that tilts
    f = write_with_sensor(tmp_path / "imu.igs.mha", sweep, status={5: "INVALID"})
    s = read_sweep(f, masks=None, orientation_sensor=NAME)
    o = s.meta["orientation_sensor"]
    assert o["name"] == NAME + "Transform" and o["rotations"].shape == (14, 3, 3)
    assert o["ok"].tolist() == [k != 5 for k in range(14)]  # a reading whose status is not OK is not used
    angle, span, note = sensor_sweep_angle(s)
    assert angle == pytest.approx(true, abs=1e-6) and span == (0, 13) and NAME in note
    assert rotation_angle_deg(o["rotations"][0].T @ o["rotations"][13]) == pytest.approx(true, abs=1e-6)
    # the same name with its Transform suffix; the image tracking is unchanged by the extra transform
    s2 = read_sweep(f, masks=None, orientation_sensor=NAME + "Transform")
    np.testing.assert_allclose(s2.poses, read_sweep(f, masks=None).poses)


def test_readings_that_cannot_give_the_angle_are_refused(tmp_path, sweep):
    f = write_with_sensor(tmp_path / "imu.igs.mha", sweep)
    with pytest.raises(SweepError, match=r"no GyroToTrackerTransform \(its per-frame transforms: ImageToReference, "
                                         r"OrientationSensorToTracker\)"):
        read_sweep(f, masks=None, orientation_sensor="GyroToTracker")
    with pytest.raises(SweepError, match="Seq_Frame0003_OrientationSensorToTrackerTransform is not a rotation"):
        read_sweep(write_with_sensor(tmp_path / "m.igs.mha", sweep, mirror=True), masks=None, orientation_sensor=NAME)
    for bad in (np.nan, np.inf):  # checked before any SVD: NumPy's SVD of an infinite matrix never returns
        f = write_with_sensor(tmp_path / f"{bad}.igs.mha", sweep, corrupt=bad)
        with pytest.raises(SweepError, match=r"Seq_Frame0003_OrientationSensorToTrackerTransform is not a rotation "
                                             r"\(non-finite values\)"):
            read_sweep(f, masks=None, orientation_sensor=NAME)
    late = write_with_sensor(tmp_path / "late.igs.mha", sweep, status={k: "INVALID" for k in range(4)})
    with pytest.raises(SweepError, match="valid readings span frames 4-13 of 0-13"):
        sensor_sweep_angle(read_sweep(late, masks=None, orientation_sensor=NAME))
    video = tmp_path / "v.mp4"
    video.write_bytes(b"\x00" * 64)
    with pytest.raises(SweepError, match="names an orientation sensor's per-frame transform in a PLUS recording"):
        read_sweep(video, masks=None, orientation_sensor=NAME, spacing=(0.3, 0.3))


def test_reconstruct_scales_the_tilt_to_the_sensors_angle(tmp_path, sweep, capsys):
    from dc2core.estimators import LinearMotion

    f = write_with_sensor(tmp_path / "imu.igs.mha", sweep)
    model = LinearMotion(np.array([0.0, 0.0, 0.3, 0.25, 0.0, 0.0])).save(tmp_path / "lin.json")
    out = tmp_path / "out"
    rc = main(["reconstruct", str(f), "--orientation-sensor", NAME, "--model", str(model), "--out", str(out),
               "--no-segmentation", "--progress-format", "none"])
    err = capsys.readouterr().err
    assert rc == 0, err
    r = json.loads((out / "report.json").read_text())
    true = sweep_angle_deg(sweep.poses)
    given = r["sweep_angle_given"]
    assert given["deg"] == pytest.approx(true, abs=1e-6) and NAME in given["source"]
    assert given["estimated_deg"] == pytest.approx(13 * 0.25, rel=1e-3)  # what the images (here: a constant) gave
    assert r["sweep_angle_deg"] == pytest.approx(true, abs=1e-3)  # the estimated trajectory turns by it
    assert r["trajectory"] == "estimated"
    rc = main(["reconstruct", str(f), "--orientation-sensor", NAME, "--sweep-angle", "20", "--model", str(model),
               "--out", str(tmp_path / "o2"), "--no-segmentation", "--progress-format", "none"])
    assert rc == 2 and "not both" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_inspect_shows_the_sensors_angle(tmp_path, sweep, capsys):
    f = write_with_sensor(tmp_path / "imu.igs.mha", sweep)
    assert main(["inspect", str(f), "--orientation-sensor", NAME, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["orientation_sensor"]["sweep_angle_deg"] == pytest.approx(sweep_angle_deg(sweep.poses), abs=1e-3)
    assert d["orientation_sensor"]["frames"] == [0, 13] and d["tracking"]["sweep_angle_deg"] == pytest.approx(
        d["orientation_sensor"]["sweep_angle_deg"], abs=1e-3)  # the tracker and the IMU agree
    assert main(["inspect", str(f), "--orientation-sensor", NAME]) == 0
    assert f"sensor        {NAME}Transform: sweep angle" in capsys.readouterr().out


def test_a_batch_rows_known_angle_wins_over_the_runs_sensor(tmp_path):
    from dc2core.batch import case_options, run_batch
    from dc2core.errors import DC2Error
    from dc2core.options import Options

    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.igs.mha").write_bytes(b"x")
    with pytest.raises(DC2Error, match="not both"):  # refused before any work, not once per case
        run_batch(tmp_path / "in", tmp_path / "out", progress_format="none",
                  options=Options(orientation_sensor=NAME, sweep_angle_deg=20.0))
    assert not (tmp_path / "out").exists()

    o = case_options(Options(orientation_sensor=NAME), {"sweep_angle_deg": 31.0})
    assert o.sweep_angle_deg == 31.0 and o.orientation_sensor is None
    assert case_options(Options(orientation_sensor=NAME), {"sweep_angle_deg": None}).orientation_sensor == NAME


def test_dc2_simulate_writes_an_orientation_sensor(tmp_path, capsys):
    out = tmp_path / "c.igs.mha"
    assert main(["simulate", "--out", str(out), "--seed", "2", "--frames", "12", "--height", "60", "--width", "80",
                 "--orientation-sensor", "--progress-format", "none"]) == 0
    s = read_sweep(out, masks=None, orientation_sensor=NAME)
    angle, span, _ = sensor_sweep_angle(s)
    assert angle == pytest.approx(sweep_angle_deg(s.poses), abs=1e-4) and span == (0, 11)
    assert NAME not in (tmp_path / "c_mask.igs.mha").read_bytes()[:20000].decode("latin-1")  # the recording's only
    assert json.loads((tmp_path / "c.json").read_text())["imu"] == {"transform": NAME, "bias_deg_s": 0.0,
                                                                      "noise_deg": 0.0}
    capsys.readouterr()
    assert main(["simulate", "--out", str(tmp_path / "d.igs.mha"), "--sensor-bias", "0.1", "--frames", "4",
                 "--progress-format", "none"]) == 2
    assert "give it too" in capsys.readouterr().err and not (tmp_path / "d.igs.mha").exists()


def test_a_manifest_names_the_sensor_per_case(tmp_path, sweep):
    from dc2core.batch import case_options, list_cases
    from dc2core.errors import DC2Error
    from dc2core.options import Options

    write_with_sensor(tmp_path / "a.igs.mha", sweep)
    (tmp_path / "m.csv").write_text(f"case,path,orientation_sensor,sweep_angle_deg\na,a.igs.mha,{NAME},\n"
                                    "b,a.igs.mha,,12.5\nc,a.igs.mha,,\n")
    a, b, c = list_cases(tmp_path / "m.csv")
    o = case_options(Options(sweep_angle_deg=30.0), a)  # the row's sensor wins over the run's angle
    assert (o.orientation_sensor, o.sweep_angle_deg) == (NAME, None)
    assert case_options(Options(orientation_sensor=NAME), b).sweep_angle_deg == 12.5
    assert case_options(Options(orientation_sensor=NAME), c).orientation_sensor == NAME  # the run's
    (tmp_path / "bad.csv").write_text(f"case,path,orientation_sensor,sweep_angle_deg\na,a.igs.mha,{NAME},20\n")
    with pytest.raises(DC2Error, match="row 2 gives both sweep_angle_deg and orientation_sensor"):
        list_cases(tmp_path / "bad.csv")


def test_a_plus_nrrd_recording_with_a_sensor_reads_the_same(tmp_path, sweep):
    from dc2core.io import write_plus_metafile, write_plus_nrrd
    from dc2core.simulate.imu import orientation_readings

    readings = orientation_readings(sweep.poses, np.arange(sweep.n_frames) * 0.05, rng=3)
    a = read_sweep(write_plus_metafile(sweep, tmp_path / "a.igs.mha", transforms={NAME: readings}), masks=None,
                   orientation_sensor=NAME)
    b = read_sweep(write_plus_nrrd(sweep, tmp_path / "b.igs.nrrd", transforms={NAME: readings}), masks=None,
                   orientation_sensor=NAME)
    np.testing.assert_allclose(a.meta["orientation_sensor"]["rotations"], b.meta["orientation_sensor"]["rotations"],
                               atol=1e-9)
    assert sensor_sweep_angle(b)[0] == pytest.approx(sweep_angle_deg(sweep.poses), abs=1e-6)
    with pytest.raises(FileFormatError, match=r"expected \(14, 4, 4\) matrices, each finite or all NaN"):
        write_plus_nrrd(sweep, tmp_path / "c.igs.nrrd", transforms={NAME: readings[:3]})
    half = readings.copy()
    half[2, 0, 0] = np.nan
    with pytest.raises(FileFormatError, match="each finite or all NaN"):
        write_plus_metafile(sweep, tmp_path / "h.igs.mha", transforms={NAME: half})
    # an all-NaN matrix is a frame without a reading: written as PLUS writes one (identity, INVALID), read as not ok
    gaps = readings.copy()
    gaps[[0, 6]] = np.nan
    for writer, name in ((write_plus_metafile, "g.igs.mha"), (write_plus_nrrd, "g.igs.nrrd")):
        o = read_sweep(writer(sweep, tmp_path / name, transforms={NAME: gaps}), masks=None,
                       orientation_sensor=NAME).meta["orientation_sensor"]
        assert o["ok"].tolist() == [k not in (0, 6) for k in range(14)]
        np.testing.assert_allclose(o["rotations"][o["ok"]], a.meta["orientation_sensor"]["rotations"][o["ok"]],
                                   atol=1e-9)
