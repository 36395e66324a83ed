"""Masks beside sweeps, colour / 4-D metafiles, hostile HDF5 and NRRD, and a byte-flip fuzz test."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dc2core.errors import DC2Error, FileFormatError, SweepError
from dc2core.io import read_sweep, write_plus_metafile
from dc2core.sweep import Sweep
from mhafactory import frames_uint8, make_mha, make_nrrd, plus_fields, rigid

SP = (0.2, 0.3)
POSES = [rigid(k) for k in range(5)]


def test_auto_mask_follows_dropped_frames(tmp_path):
    fr = frames_uint8(5)
    p = make_mha(tmp_path / "case.igs.mha", fr, plus_fields(POSES, SP, status={2: "INVALID"}))
    m = (frames_uint8(5, seed=3) > 128).astype(np.uint8)
    make_mha(tmp_path / "case_mask.igs.mha", m)  # one mask per frame of the file
    s = read_sweep(p)
    assert np.array_equal(s.masks, m[[0, 1, 3, 4]]) and s.meta["masks"].endswith("case_mask.igs.mha")
    make_mha(tmp_path / "case_mask.igs.mha", m[[0, 1, 3, 4]])  # or one per kept frame
    assert np.array_equal(read_sweep(p).masks, m[[0, 1, 3, 4]])


def test_explicit_mask_path_and_other_extension(tmp_path):
    fr = frames_uint8(3)
    p = make_mha(tmp_path / "case.seq.mha", fr, plus_fields(POSES[:3], SP))
    m = (fr > 50).astype(np.uint8)
    make_mha(tmp_path / "case_mask.mha", m)  # found by "auto" through the fallback list
    assert np.array_equal(read_sweep(p).masks, m)
    make_mha(tmp_path / "labels.mha", 1 - m)
    assert np.array_equal(read_sweep(p, masks=tmp_path / "labels.mha").masks, 1 - m)
    with pytest.raises(FileFormatError, match="not found"):
        read_sweep(p, masks=tmp_path / "nope.mha")


def test_mask_shape_mismatch(tmp_path):
    p = make_mha(tmp_path / "case.igs.mha", frames_uint8(3), plus_fields(POSES[:3], SP))
    make_mha(tmp_path / "case_mask.igs.mha", frames_uint8(3, h=7))
    with pytest.raises(SweepError, match="mask frames are"):
        read_sweep(p)


def test_nrrd_mask_beside_nrrd(tmp_path):
    fr = frames_uint8(3)
    kw = dict(kinds="domain domain domain list", directions="(0.3,0,0) (0,0.2,0) (0,0,1) none")
    p = make_nrrd(tmp_path / "c.seq.nrrd", np.transpose(fr, (2, 1, 0))[:, :, None, :], **kw)
    m = (fr > 90).astype(np.uint8)
    make_nrrd(tmp_path / "c_mask.seq.nrrd", np.transpose(m, (2, 1, 0))[:, :, None, :], **kw)
    assert np.array_equal(read_sweep(p).masks, m)


def test_rgb_and_4d_metafiles(tmp_path):
    fr = frames_uint8(2)
    rgb = np.repeat(fr[..., None], 3, axis=-1)
    p = tmp_path / "rgb.mha"
    p.write_bytes(b"ObjectType = Image\nNDims = 4\nDimSize = 5 6 1 2\nElementNumberOfChannels = 3\n"
                  b"ElementType = MET_UCHAR\nElementSpacing = 0.1 0.1 1 1\nElementDataFile = LOCAL\n" + rgb.tobytes())
    s = read_sweep(p)
    assert s.frames.shape == (2, 6, 5) and np.array_equal(s.frames, fr)


def test_hostile_hdf5_is_refused_without_allocation(tmp_path):
    p = tmp_path / "big.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("frames", shape=(200000, 480, 640), dtype="u1", chunks=(1, 480, 640))  # nothing written
        f["tforms"] = np.tile(np.eye(4), (200000, 1, 1))
    with pytest.raises(FileFormatError, match="only 0 are stored"):
        read_sweep(p, calibration={"spacing": (1, 1), "image_to_tool": np.eye(4)})


def test_nrrd_unknown_type_and_huge_gzip(tmp_path):
    p = tmp_path / "t.seq.nrrd"
    p.write_bytes(b"NRRD0004\ntype: quaternion\ndimension: 3\nsizes: 5 6 3\nencoding: raw\n\n" + b"\0" * 90)
    with pytest.raises(FileFormatError):
        read_sweep(p, spacing=(1, 1))
    import gzip

    q = tmp_path / "g.seq.nrrd"
    q.write_bytes(b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 100000 100000 1000\nkinds: domain domain list\n"
                  b"encoding: gzip\n\n" + gzip.compress(b"\0" * 1000))
    with pytest.raises(FileFormatError, match="compressed bytes can hold"):
        read_sweep(q, spacing=(1, 1))


def _valid_file(tmp_path, kind):
    fr = frames_uint8(3)
    if kind == "nrrd":
        return make_nrrd(tmp_path / "f.seq.nrrd", np.transpose(fr, (2, 1, 0))[:, :, None, :],
                         kinds="domain domain domain list", directions="(0.3,0,0) (0,0.2,0) (0,0,1) none",
                         extra="axis 3 index values:=0 1 2\n").read_bytes()
    s = Sweep(frames=fr, spacing=SP, poses=np.stack(POSES[:3]), timestamps=np.arange(3.0), name="f")
    return write_plus_metafile(s, tmp_path / "f.igs.mha", compress=kind == "zlib", overwrite=True).read_bytes()


@pytest.mark.parametrize("kind", ["raw", "zlib", "nrrd"])
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_file_fails_only_with_project_errors(tmp_path, kind, data):
    raw = bytearray(_valid_file(tmp_path, kind))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.sampled_from([0, 10, 32, 44, 45, 48, 57, 61, 255]) | st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    p = tmp_path / ("fuzz.seq.nrrd" if kind == "nrrd" else "fuzz.igs.mha")
    p.write_bytes(bytes(raw))
    try:
        s = read_sweep(p, masks=None, spacing=(1, 1))
    except DC2Error:
        return
    assert s.n_frames >= 1 and s.frames.ndim == 3
