"""The dataset manifest (`dc2 train`, `dc2 evaluate`, `dc2 train-speckle`, segmentation training):
per-row calibration_path / transforms_path / pixel_spacing / poses_csv, as `dc2 batch` has them,
so that TUS-REC scans, Slicer recordings and image folders can be trained and scored; spreadsheet
CSVs; unique, plain case names."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dc2core.errors import FileFormatError
from dc2core.io import read_sweep
from dc2core.io.manifest import read_manifest, read_row_sweep
from mhafactory import frames_uint8, rigid
from test_tusrec_video import _calib_csv, _h5, _poses_csv


def _dataset(d):
    """A TUS-REC scan with its calib_matrix.csv, and a PNG folder with its poses and pixel size."""
    fr = frames_uint8(4, 12, 16)
    tf = np.stack([rigid(k) for k in range(4)])
    _h5(d / "scan01.h5", fr, tf)
    _calib_csv(d / "calib_matrix.csv", np.diag([0.229, 0.220, 1, 1]), rigid(3))
    (d / "pngs").mkdir()
    for k in range(4):
        cv2.imwrite(str(d / "pngs" / f"f{k:02d}.png"), fr[k])
    _poses_csv(d / "pngs_poses.csv", tf)
    return fr, tf


def test_rows_carry_what_their_files_do_not(tmp_path):
    fr, tf = _dataset(tmp_path)
    (tmp_path / "manifest.csv").write_text(
        "case,patient,split,path,calibration_path,pixel_spacing,poses_csv\n"
        "t,P1,train,scan01.h5,calib_matrix.csv,,\n"
        "p,P2,test,pngs,,0.2 0.25,pngs_poses.csv\n")
    t, p = read_manifest(tmp_path)
    assert t["calibration_path"] == str(tmp_path / "calib_matrix.csv") and p["pixel_spacing"] == (0.2, 0.25)
    st = read_row_sweep(t)
    want = read_sweep(tmp_path / "scan01.h5", calibration=tmp_path / "calib_matrix.csv")
    np.testing.assert_allclose(st.poses, want.poses, atol=1e-12)
    sp = read_row_sweep(p)
    assert sp.spacing == (0.2, 0.25) and sp.n_frames == 4 and sp.poses is not None
    with pytest.raises(Exception, match="calibration"):  # without the column: refused, naming what it needs
        read_sweep(tmp_path / "scan01.h5")


def test_spreadsheet_manifests_and_case_names(tmp_path):
    _dataset(tmp_path)
    (tmp_path / "manifest.csv").write_bytes(
        "\ufeffcase;patient;split;path;calibration_path\n t ; P1 ; train ; scan01.h5 ; calib_matrix.csv \n".encode())
    assert read_manifest(tmp_path)[0]["case"] == "t"
    for body, words in [("a,P1,train,scan01.h5\na,P2,test,scan01.h5\n", "listed twice"),
                        ("a/b,P1,train,scan01.h5\n", "not a plain name"),
                        ("a,P1,train,pngs\n", None)]:
        (tmp_path / "manifest.csv").write_text("case,patient,split,path\n" + body)
        if words is None:
            assert read_manifest(tmp_path)[0]["pixel_spacing"] is None
            continue
        with pytest.raises(FileFormatError, match=words):
            read_manifest(tmp_path)
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,pixel_spacing\na,P1,train,pngs,0.2\n")
    with pytest.raises(FileFormatError, match="line 2: pixel_spacing must be two numbers 'SX SY'"):
        read_manifest(tmp_path)
