"""TUS-REC h5 scans, videos, image folders and poses CSVs."""
from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest

from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_calibration, read_poses_csv, read_sweep
from mhafactory import frames_uint8, rigid

T = 4


def _h5(path, frames, tforms):
    with h5py.File(path, "w") as f:
        f["frames"] = frames
        f["tforms"] = tforms
    return path


def _calib_csv(path, scale, image_to_tool, header=True):
    rows = []
    if header:
        rows.append("tform_image_pixel_to_image_mm")
    rows += [",".join(repr(float(v)) for v in r) for r in scale]
    if header:
        rows.append("tform_image_mm_to_tool")
    rows += [",".join(repr(float(v)) for v in r) for r in image_to_tool]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize("header", [True, False])
def test_tusrec_with_calibration_csv(tmp_path, header):
    fr = frames_uint8(T, 12, 16)
    tf = np.stack([rigid(k) for k in range(T)])
    i2t = rigid(3)
    cal = _calib_csv(tmp_path / "calib_matrix.csv", np.diag([0.229, 0.220, 1, 1]), i2t, header=header)
    s = read_sweep(_h5(tmp_path / "scan01.h5", fr, tf), calibration=cal)
    assert np.array_equal(s.frames, fr) and s.name == "scan01" and s.meta["format"] == "tusrec-h5"
    assert s.spacing == pytest.approx((0.229, 0.220))
    assert s.meta["spacing_source"] == "calibration" and s.meta["pose_source"] == "tforms @ calibration"
    one_pixel = np.eye(4)
    one_pixel[:2, 3] = 0.229, 0.220  # TUS-REC's pixel coordinates start at 1
    np.testing.assert_allclose(s.poses, tf @ i2t @ one_pixel, atol=1e-9)


def _tusrec_points(h, w):
    """The TUS-REC baseline's reference_image_points((h, w), (h, w)) (utils/plot_functions.py):
    flip(cartesian_prod(linspace(1, h, h), linspace(1, w, w))): x = column + 1, y = row + 1, row by row."""
    rows, cols = np.meshgrid(np.linspace(1, h, h), np.linspace(1, w, w), indexing="ij")
    return np.stack([cols.ravel(), rows.ravel(), np.zeros(h * w), np.ones(h * w)])


def test_tusrec_pixels_land_where_the_challenge_puts_them(tmp_path):
    """Every pixel at the challenge's position: tforms[i] @ image_mm_to_tool @ pixel_to_mm @ p, p
    its 1-based coordinates (the baseline's Transf2DDFs.py / generate_ddf_from_label.py), and the
    pixel errors DC2 computes equal the challenge's GPE / LPE on those points."""
    from dc2core.metrics import landmark_errors, pixel_errors

    h, w = 9, 12
    scale = np.diag([0.229, 0.220, 1, 1])
    i2t = rigid(3)
    tf = np.stack([rigid(k) for k in range(T)])
    cal = _calib_csv(tmp_path / "calib_matrix.csv", scale, i2t)
    s = read_sweep(_h5(tmp_path / "scan.h5", frames_uint8(T, h, w), tf), calibration=cal)
    pts = _tusrec_points(h, w)
    tus = tf @ i2t @ scale @ pts  # (T, 4, h*w), the challenge's pixel order
    rows, cols = np.divmod(np.arange(h * w), w)
    dc2 = s.pixel_to_world() @ np.stack([cols, rows, 0 * cols, 1 + 0 * cols]).astype(float)
    np.testing.assert_allclose(dc2, tus, atol=1e-9)
    d = read_sweep(tmp_path / "scan.h5", calibration={"spacing": (0.229, 0.220), "image_to_tool": i2t})
    np.testing.assert_allclose(d.poses, s.poses, atol=1e-12)  # the dict is the same calibration

    pred_tf = np.stack([rigid(k) @ rigid(1) if k else rigid(0) for k in range(T)])  # a wrong estimate
    mm = scale @ pts  # frame-to-frame transforms in image mm, as the baseline's LabelTransform
    gt = np.stack([np.linalg.inv(i2t) @ np.linalg.inv(tf[0]) @ tf[k] @ i2t for k in range(1, T)])
    gp = np.stack([np.linalg.inv(i2t) @ np.linalg.inv(pred_tf[0]) @ pred_tf[k] @ i2t for k in range(1, T)])
    gpe = np.linalg.norm(((gt - gp) @ mm)[:, :3], axis=1).mean()
    lt = np.stack([np.linalg.inv(i2t) @ np.linalg.inv(tf[k - 1]) @ tf[k] @ i2t for k in range(1, T)])
    lp = np.stack([np.linalg.inv(i2t) @ np.linalg.inv(pred_tf[k - 1]) @ pred_tf[k] @ i2t for k in range(1, T)])
    lpe = np.linalg.norm(((lt - lp) @ mm)[:, :3], axis=1).mean()
    p = read_sweep(_h5(tmp_path / "pred.h5", frames_uint8(T, h, w), pred_tf), calibration=cal)
    e = pixel_errors(s.poses, p.poses, spacing=s.spacing, frame_shape=(h, w), step=1)
    assert e["gpe_mm"] == pytest.approx(gpe, rel=1e-9) and e["lpe_mm"] == pytest.approx(lpe, rel=1e-9)
    # landmarks as a TUS-REC landmark file holds them: (frame, x, y), x and y 1-based; the baseline
    # reads the DDF of frame f (>= 1) at [f - 1, :, y - 1, x - 1]
    lm = np.array([[1, 1, 1], [2, 12, 9], [3, 5, 7], [3, 12, 1]])
    ddf = ((gt - gp) @ mm)[:, :3].reshape(T - 1, 3, h, w)
    gle = np.linalg.norm(ddf[lm[:, 0] - 1, :, lm[:, 2] - 1, lm[:, 1] - 1], axis=1).mean()
    ldf = ((lt - lp) @ mm)[:, :3].reshape(T - 1, 3, h, w)
    lle = np.linalg.norm(ldf[lm[:, 0] - 1, :, lm[:, 2] - 1, lm[:, 1] - 1], axis=1).mean()
    le = landmark_errors(s.poses, p.poses, np.stack([lm[:, 0], lm[:, 2] - 1, lm[:, 1] - 1], axis=1),
                         spacing=s.spacing)
    assert le["gle_mm"] == pytest.approx(gle, rel=1e-9) and le["lle_mm"] == pytest.approx(lle, rel=1e-9)


def test_tusrec_with_dict_and_errors(tmp_path):
    p = _h5(tmp_path / "s.h5", frames_uint8(T), np.stack([rigid(k) for k in range(T)]))
    s = read_sweep(p, calibration={"spacing": (0.2, 0.3), "image_to_tool": np.eye(4)})
    assert s.spacing == (0.2, 0.3)
    with pytest.raises(SweepError, match="calibration="):
        read_sweep(p)
    with pytest.raises(SweepError, match="lacks"):
        read_sweep(p, calibration={"spacing": (0.2, 0.3)})
    (tmp_path / "bad.csv").write_text("1,2,3\n")
    with pytest.raises(FileFormatError, match="8 numeric rows"):
        read_calibration(tmp_path / "bad.csv")
    bad = _h5(tmp_path / "b.h5", frames_uint8(T), np.zeros((T - 1, 4, 4)))
    with pytest.raises(FileFormatError, match="'tforms' must be"):
        read_sweep(bad, calibration={"spacing": (1, 1), "image_to_tool": np.eye(4)})


def _write_avi(path, frames):
    t, h, w = frames.shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h), True)
    assert vw.isOpened()
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    vw.release()
    return path


def _smooth_frames(t=5, h=48, w=64):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(128 + 100 * np.sin(x / 7.0 + k) * np.cos(y / 9.0)).astype(np.uint8) for k in range(t)])


def test_mjpg_avi_video(tmp_path):
    fr = _smooth_frames()
    p = _write_avi(tmp_path / "clip.avi", fr)
    s = read_sweep(p, spacing=(0.25, 0.25))
    assert s.frames.shape == fr.shape and s.frames.dtype == np.uint8
    assert np.abs(s.frames.astype(float) - fr).mean() < 6  # lossy codec
    assert s.poses is None and s.name == "clip" and s.meta["format"] == "video"
    with pytest.raises(SweepError, match="spacing"):
        read_sweep(p)


def _png_folder(folder, frames):
    folder.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{k}.png"), f)
    return folder


def _poses_csv(path, poses, header=True, order=None):
    rows = ["frame," + ",".join(f"m{i}{j}" for i in range(4) for j in range(4))] if header else []
    for k in (order if order is not None else range(len(poses))):
        rows.append(",".join([str(k)] + [repr(float(v)) for v in poses[k].ravel()]))
    path.write_text("\n".join(rows) + "\n")
    return path


def test_png_folder_natural_order_and_poses_csv(tmp_path):
    fr = frames_uint8(12, 6, 5)
    folder = _png_folder(tmp_path / "frames", fr)  # frame10 must come after frame9
    poses = np.stack([rigid(k) for k in range(12)])
    csv = _poses_csv(tmp_path / "trajectory.csv", poses, order=list(range(12))[::-1])
    s = read_sweep(folder, spacing=(0.1, 0.1), poses_csv=csv)
    assert np.array_equal(s.frames, fr) and s.name == "frames" and s.meta["format"] == "image-folder"
    np.testing.assert_allclose(s.poses, poses, atol=1e-12)


def test_png_mask_folder_auto_and_explicit(tmp_path):
    fr = frames_uint8(3, 6, 5)
    folder = _png_folder(tmp_path / "frames", fr)
    m = (fr > 100).astype(np.uint8) * 255
    _png_folder(tmp_path / "frames_mask", m)
    s = read_sweep(folder, spacing=(0.1, 0.1))
    assert np.array_equal(s.masks, (m > 0).astype(np.uint8))
    assert read_sweep(folder, spacing=(0.1, 0.1), masks=tmp_path / "frames_mask").masks is not None
    assert read_sweep(folder, spacing=(0.1, 0.1), masks=None).masks is None


@pytest.mark.parametrize("text, exc, words", [
    ("0," + ",".join(["1"] * 15) + "\n", FileFormatError, "16 values, expected 17"),
    ("0,1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n", SweepError, "indices"),
    ("a,b\n0,x,0\n", FileFormatError, "not numeric"),
])
def test_bad_poses_csv(tmp_path, text, exc, words):
    (tmp_path / "p.csv").write_text(text)
    with pytest.raises(exc, match=words):
        read_poses_csv(tmp_path / "p.csv", 2)


def test_poses_csv_sheared_row(tmp_path):
    poses = np.stack([rigid(k) for k in range(2)])
    poses[1, 0, 1] += 0.2
    with pytest.raises(SweepError, match="pose of frame 1 is not rigid"):
        read_poses_csv(_poses_csv(tmp_path / "p.csv", poses), 2)


def test_poses_csv_from_a_spreadsheet_and_a_nan_index(tmp_path):
    """Excel's UTF-8 CSV starts with a byte-order mark and may quote numbers and end rows with empty
    cells: the first row is a pose all the same. A NaN frame index is one line naming the row."""
    poses = np.stack([rigid(k) for k in range(3)])
    rows = ['"' + '","'.join([str(k)] + [repr(float(v)) for v in poses[k].ravel()]) + '",,' for k in range(3)]
    (tmp_path / "x.csv").write_text("\ufeff" + "\r\n".join(rows) + "\r\n", encoding="utf-8")
    np.testing.assert_allclose(read_poses_csv(tmp_path / "x.csv", 3), poses, atol=1e-12)
    (tmp_path / "n.csv").write_text("\n".join(",".join([k] + ["0"] * 16) for k in ("0", "nan", "2")) + "\n")
    with pytest.raises(SweepError, match=r"pose row 2 has frame index nan; expected whole numbers 0\.\.2"):
        read_poses_csv(tmp_path / "n.csv", 3)


def test_image_folder_named_by_time_is_read_in_time_order_and_one_bit_depth(tmp_path):
    """Frames named str(time.time()) have decimals of any length: 1700000000.05 comes before
    1700000000.1 (a whole-number sort of the decimals would put it after .15). A folder mixing 8-bit
    and 16-bit images is refused (one scale for the stack would make the 8-bit ones dark)."""
    folder = tmp_path / "byt"
    folder.mkdir()
    stamps = [1700000000.05, 1700000000.1, 1700000000.15, 1700000000.2, 1700000000.25]
    for k, t in enumerate(stamps):
        cv2.imwrite(str(folder / f"{t!r}.png"), np.full((8, 10), 40 * k + 10, np.uint8))
    s = read_sweep(folder, spacing=(0.2, 0.2), masks=None)
    assert s.frames[:, 0, 0].tolist() == [10, 50, 90, 130, 170]
    assert s.meta["spacing_source"] == "spacing="
    cv2.imwrite(str(folder / "1700000000.3.png"), np.full((8, 10), 4000, np.uint16))
    with pytest.raises(FileFormatError, match=r"uint16 \(16-bit\), the first one \(1700000000.05.png\) is uint8"):
        read_sweep(folder, spacing=(0.2, 0.2), masks=None)


def test_a_video_cut_short_reads_with_a_warning(tmp_path):
    p = _write_avi(tmp_path / "clip.avi", _smooth_frames(t=12))
    data = p.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    s = read_sweep(cut, spacing=(0.25, 0.25))
    assert 0 < s.n_frames < 12
    assert s.meta["read_warnings"] == [f"the video's container declares 12 frames, {s.n_frames} could be decoded: "
                                       "the file may be truncated"]
    assert "read_warnings" not in read_sweep(p, spacing=(0.25, 0.25)).meta


def test_image_folder_stops_past_the_decoded_size_limit(tmp_path, monkeypatch):
    from dc2core.errors import ResourceError
    from dc2core.io import _common

    folder = _png_folder(tmp_path / "frames", frames_uint8(6, 40, 50))
    monkeypatch.setattr(_common, "MAX_DECODED_BYTES", 5 * 40 * 50)  # 5 frames' worth
    with pytest.raises(ResourceError, match="the folder's 6 images decode to more than"):
        read_sweep(folder, spacing=(0.2, 0.2), masks=None)


def test_the_pipelines_trajectory_csv_is_a_poses_csv(tmp_path):
    """dc2 reconstruct's trajectory.csv (17 columns and its two of uncertainty) is what --poses-csv
    takes, by its header's names; the columns in another order read the same."""
    from dc2core.report import write_trajectory_csv
    from dc2core.uncertainty import TrajectoryUncertainty

    poses = np.stack([rigid(k) for k in range(3)])
    band = TrajectoryUncertainty(centre_std_mm=np.array([0.0, 0.5, 1.0]), corner_std_mm=np.array([0.0, 0.7, 1.4]),
                                 centre_p90_mm=np.array([0.0, 0.9, 1.8]), final_drift_mm_p90=1.8,
                                 final_drift_mm_p50=0.9, sweep_length_mm_interval=(9.0, 11.0),
                                 length_ratio_interval=(0.9, 1.1))
    write_trajectory_csv(poses, tmp_path / "trajectory.csv", uncertainty=band)
    assert (tmp_path / "trajectory.csv").read_text().splitlines()[0].endswith(",centre_std_mm,corner_std_mm")
    np.testing.assert_allclose(read_poses_csv(tmp_path / "trajectory.csv", 3), poses, atol=1e-6)
    names = ["note"] + [f"m{r}{c}" for r in range(4) for c in range(4)][::-1] + ["frame"]
    rows = [",".join(names)] + [",".join(["x"] + [repr(float(v)) for v in poses[k].ravel()][::-1] + [str(k)])
                                for k in range(3)]
    (tmp_path / "shuffled.csv").write_text("\n".join(rows) + "\n")
    np.testing.assert_allclose(read_poses_csv(tmp_path / "shuffled.csv", 3), poses, atol=1e-12)
    (tmp_path / "short.csv").write_text(rows[0] + "\n" + rows[1].rsplit(",", 1)[0] + "\n")
    with pytest.raises(FileFormatError, match="line 2 has 17 values, its header names 18 columns"):
        read_poses_csv(tmp_path / "short.csv", 1)
