"""Every broken input fails promptly with a project error naming the file and the problem."""
from __future__ import annotations

import time
import zlib

import numpy as np
import pytest

from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep
from mhafactory import frames_uint8, make_mha, mat_str, plus_fields, rigid

FR = frames_uint8(3)
POSES = [rigid(k) for k in range(3)]
SP = (0.2, 0.2)


def _header(dims="5 6 3", etype="MET_UCHAR", extra=""):
    return (f"ObjectType = Image\nNDims = 3\nDimSize = {dims}\nElementType = {etype}\n{extra}"
            "ElementDataFile = LOCAL\n").encode()


def _with_frame_field(k, key, value):
    ff = plus_fields(POSES, SP)
    ff[k][key] = value
    return ff


def _sheared():
    """Unit-norm but non-orthogonal columns (a 17 degree shear), pixel scale folded in."""
    m = np.eye(4)
    m[:3, 1] = [np.sin(0.3), np.cos(0.3), 0.0]
    return m @ np.diag([SP[0], SP[1], 1, 1])


def empty(d):
    (d / "e.igs.mha").write_bytes(b"")
    return d / "e.igs.mha"


def random_bytes(d):
    (d / "r.igs.mha").write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return d / "r.igs.mha"


def header_only(d):
    (d / "h.mha").write_bytes(_header())
    return d / "h.mha"


def header_no_elementdatafile(d):
    (d / "h.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 5 6 3\n")
    return d / "h.mha"


def truncated(d):
    p = make_mha(d / "t.mha", FR)
    p.write_bytes(p.read_bytes()[:-7])
    return p


def huge_dims(d):
    (d / "big.mha").write_bytes(_header(dims="100000 100000 100000") + b"\0" * 100)
    return d / "big.mha"


def huge_dims_compressed(d):
    comp = zlib.compress(b"\0" * 1000)
    (d / "bigc.mha").write_bytes(_header(dims="100000 100000 100000",
                                         extra=f"CompressedData = True\nCompressedDataSize = {len(comp)}\n")
                                 + comp)
    return d / "bigc.mha"


def zero_frames(d):
    (d / "z.mha").write_bytes(_header(dims="5 6 0"))
    return d / "z.mha"


def transform_15_numbers(d):
    return make_mha(d / "f.igs.mha", FR, _with_frame_field(1, "ImageToReferenceTransform", " ".join(["1"] * 15)))


def transform_nan(d):
    bad = np.eye(4)
    bad[0, 3] = np.nan
    return make_mha(d / "n.igs.mha", FR, _with_frame_field(2, "ImageToReferenceTransform", mat_str(bad)))


def transform_sheared(d):
    return make_mha(d / "s.igs.mha", FR, _with_frame_field(1, "ImageToReferenceTransform", mat_str(_sheared())))


def all_invalid(d):
    return make_mha(d / "i.igs.mha", FR, plus_fields(POSES, SP, status={0: "INVALID", 1: "INVALID", 2: "INVALID"}))


def compressed_flag_on_raw(d):
    return make_mha(d / "c.mha", FR, data=FR.tobytes(), extra={"CompressedData": "True"})


def unknown_element_type(d):
    return make_mha(d / "u.mha", FR, element_type="MET_QUATERNION")


def bad_orientation(d):
    return make_mha(d / "o.mha", FR, extra={"UltrasoundImageOrientation": "XY"})


def missing_raw(d):
    p = make_mha(d / "m.mhd", FR, raw_name="m.raw")
    (d / "m.raw").unlink()
    return p


def corrupt_video(d):
    (d / "v.avi").write_bytes(b"RIFF\x00\x00\x00\x00AVI LIST" + np.random.default_rng(2).bytes(2000))
    return d / "v.avi"


def directory_as_file(d):
    (d / "folder.igs.mha").mkdir()
    return d / "folder.igs.mha"


def unknown_extension(d):
    (d / "x.xyz").write_bytes(b"hello world\n")
    return d / "x.xyz"


def missing_file(d):
    return d / "nothere.igs.mha"


def fake_h5(d):
    (d / "x.h5").write_bytes(b"not hdf5 at all")
    return d / "x.h5"


def truncated_nrrd(d):
    p = d / "t.seq.nrrd"
    p.write_bytes(b"NRRD0004\ntype: unsigned char\ndimension: 4\nsizes: 5 6 1 3\nkinds: domain domain domain list\n"
                  b"encoding: raw\n\n" + b"\0" * 20)
    return p


def empty_image_folder(d):
    (d / "frames").mkdir()
    (d / "frames" / "notes.txt").write_text("x")
    return d / "frames"


CASES = [
    (empty, FileFormatError, "empty file"),
    (random_bytes, FileFormatError, "not"),
    (header_only, FileFormatError, "needs 90 bytes"),
    (header_no_elementdatafile, FileFormatError, "ElementDataFile"),
    (truncated, FileFormatError, "truncated"),
    (huge_dims, FileFormatError, "DimSize too large"),
    (huge_dims_compressed, FileFormatError, "compressed bytes can hold"),
    (zero_frames, FileFormatError, "zero frames"),
    (transform_15_numbers, FileFormatError, "Seq_Frame0001_ImageToReferenceTransform has 15 numbers"),
    (transform_nan, SweepError, "Seq_Frame0002_ImageToReferenceTransform contains NaN"),
    (transform_sheared, SweepError, "Seq_Frame0001_ImageToReferenceTransform is not rigid"),
    (all_invalid, SweepError, "all transforms INVALID"),
    (compressed_flag_on_raw, FileFormatError, "not zlib"),
    (unknown_element_type, FileFormatError, "unknown ElementType 'MET_QUATERNION'"),
    (bad_orientation, FileFormatError, "UltrasoundImageOrientation"),
    (missing_raw, FileFormatError, "'m.raw' not found"),
    (corrupt_video, FileFormatError, "video"),
    (directory_as_file, FileFormatError, "is a directory"),
    (unknown_extension, FileFormatError, "unknown extension"),
    (missing_file, FileFormatError, "no such file"),
    (fake_h5, FileFormatError, "extension but not its content"),
    (truncated_nrrd, FileFormatError, "truncated"),
    (empty_image_folder, FileFormatError, "no frame images"),
]


@pytest.mark.parametrize("make, exc, words", CASES, ids=[c[0].__name__ for c in CASES])
def test_bad_input_fails_with_named_file(tmp_path, make, exc, words):
    path = make(tmp_path)
    t0 = time.perf_counter()
    with pytest.raises(exc) as info:
        read_sweep(path, spacing=(0.2, 0.2), masks=None)
    assert time.perf_counter() - t0 < 5.0  # loose: the point is no huge read or allocation
    msg = str(info.value)
    assert words in msg
    assert path.name in msg or (info.value.path is not None and info.value.path.name in msg)


def test_mask_frame_count_must_match(tmp_path):
    p = make_mha(tmp_path / "case.igs.mha", FR, plus_fields(POSES, SP))
    make_mha(tmp_path / "case_mask.igs.mha", frames_uint8(2))
    with pytest.raises(SweepError, match="mask has 2 frames"):
        read_sweep(p)


def test_missing_spacing_for_untracked_file_without_element_spacing(tmp_path):
    p = tmp_path / "n.mha"
    p.write_bytes(_header() + FR.tobytes())
    with pytest.raises(SweepError, match="pass spacing"):
        read_sweep(p)
    assert read_sweep(p, spacing=(0.1, 0.3)).spacing == (0.1, 0.3)
