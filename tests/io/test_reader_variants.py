"""Files written the way PLUS (IGSIO), 3D Slicer, ITK / SimpleITK and TUS-REC write them.

Each test writes a real file in that tool's layout (checked against the tool's source: IGSIO's
vtkIGSIOMetaImageSequenceIO / vtkIGSIONrrdSequenceIO, Slicer's vtkITKImageSequenceWriter and
vtkMRMLLinearTransformSequenceStorageNode, ITK's MetaImageIO through SimpleITK, the TUS-REC
baseline's loaders) and reads it with the real readers.
"""
from __future__ import annotations

import gzip
import zlib

import h5py
import numpy as np
import pytest
import SimpleITK as sitk

from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep
from mhafactory import frames_uint8, plus_fields, rigid

SP = (0.3, 0.2)
T, H, W = 4, 6, 5
LUMA = np.array([0.299, 0.587, 0.114])


def _grey(rgb):
    return np.clip(np.rint(rgb.astype(np.float64) @ LUMA), 0, 255).astype(np.uint8)


def _plus_header(dims, *, kinds=None, ndims=3, extra=(), fields=(), nl="\n", edf="LOCAL", compressed=None):
    """A header in the order and spelling IGSIO writes it (DimSize / Kinds padded to 40 characters)."""
    lines = ["ObjectType = Image", f"NDims = {ndims}", "BinaryData = True", "BinaryDataByteOrderMSB = False"]
    if compressed is None:
        lines += ["CompressedData = False", "CompressedDataSize = "]
    else:
        lines += ["CompressedData = True", f"CompressedDataSize = {compressed}" + " " * 20]
    lines.append(f"DimSize = {dims}")
    if kinds:
        lines.append(f"Kinds = {kinds}")
    lines += ["TransformMatrix = 1 0 0 0 1 0 0 0 1", "Offset = 0 0 0", "CenterOfRotation = 0 0 0",
              "AnatomicalOrientation = RAI", "ElementSpacing = 1 1 1", *extra, "ElementType = MET_UCHAR",
              "UltrasoundImageOrientation = MF", "UltrasoundImageType = BRIGHTNESS"]
    for k, ff in enumerate(fields):
        lines += [f"Seq_Frame{k:04d}_{key} = {v}" for key, v in ff.items()]
        lines.append(f"Seq_Frame{k:04d}_ImageStatus = OK")
    lines.append(f"ElementDataFile = {edf}")
    return (nl.join(lines) + nl).encode()


def _poses(t=T):
    return np.stack([rigid(k) for k in range(t)])


# ---------------------------------------------------------------------------------------------
# PLUS metafiles
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("compress", [False, True])
def test_plus_rgb_metafile_with_vector_kind_and_channel_count_in_dimsize(tmp_path, compress):
    """IGSIO writes colour frames as NDims = 3, DimSize = 3 W H T, Kinds = vector domain domain list."""
    rgb = np.random.default_rng(5).integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    data = rgb.tobytes()  # channels fastest, then columns, rows, frames: DimSize 3 W H T
    if compress:
        data = zlib.compress(data)
    hdr = _plus_header(f"3 {W} {H}                   {T}", kinds="vector domain domain              list",
                       extra=["ElementNumberOfChannels = 3"], fields=plus_fields(_poses(), SP),
                       compressed=len(data) if compress else None)
    p = tmp_path / "rgb.igs.mha"
    p.write_bytes(hdr + data)
    s = read_sweep(p)
    assert np.array_equal(s.frames, _grey(rgb))
    np.testing.assert_allclose(s.poses, _poses(), atol=1e-9)
    assert s.spacing == pytest.approx(SP)


def test_plus_rgb_metafile_channel_disagreement_names_the_file(tmp_path):
    hdr = _plus_header(f"3 {W} {H} {T}", kinds="vector domain domain list", extra=["ElementNumberOfChannels = 4"])
    p = tmp_path / "bad.igs.mha"
    p.write_bytes(hdr + bytes(3 * W * H * T))
    with pytest.raises(FileFormatError, match="DimSize gives 3 channels") as info:
        read_sweep(p, spacing=SP)
    assert "bad.igs.mha" in str(info.value)


def test_plus_one_frame_sequence_has_ndims_3_and_two_sizes(tmp_path):
    """IGSIO counts the time axis in NDims even for one frame, whose DimSize / Kinds have two entries."""
    fr = frames_uint8(1, H, W)
    p = tmp_path / "one.igs.mha"
    p.write_bytes(_plus_header(f"{W} {H}", kinds="domain domain") + fr.tobytes())
    s = read_sweep(p, spacing=SP)
    assert s.n_frames == 1 and np.array_equal(s.frames, fr)


def test_plus_metafile_crlf_bom_utf8_and_keys_in_any_order(tmp_path):
    """A header edited on Windows (CRLF, UTF-8 BOM, a non-ASCII custom value), keys reordered."""
    fr = frames_uint8(T, H, W)
    lines = _plus_header(f"{W} {H} {T}", kinds="domain domain list", fields=plus_fields(_poses(), SP),
                         extra=["DeviceName = Sonde linéaire"]).decode().splitlines()
    body = lines[1:-1]
    body = [ln for ln in body if ln.startswith("Seq_Frame")][::-1] + [ln for ln in body if not ln.startswith("Seq_")]
    text = "\r\n".join([lines[0], *body, lines[-1]]) + "\r\n"
    p = tmp_path / "win.igs.mhd"
    p.write_bytes(b"\xef\xbb\xbf" + text.replace("LOCAL", "win.raw").encode("utf-8"))
    (tmp_path / "win.raw").write_bytes(fr.tobytes())
    s = read_sweep(p)
    assert np.array_equal(s.frames, fr) and s.name == "win"
    np.testing.assert_allclose(s.poses, _poses(), atol=1e-9)


def test_plus_frame_numbers_past_9999(tmp_path):
    """PLUS numbers frames %04d: frame 10000 is Seq_Frame10000_..., and must stay in order."""
    n = 10003
    mats = [rigid(k % 7) for k in range(n)]
    ff = plus_fields(mats, SP)
    p = tmp_path / "long.igs.mha"
    fr = (np.arange(n, dtype=np.int64) % 251).astype(np.uint8)[:, None, None] * np.ones((1, 2, 2), np.uint8)
    p.write_bytes(_plus_header(f"2 2 {n}", kinds="domain domain list", fields=ff) + fr.tobytes())
    s = read_sweep(p)
    assert s.n_frames == n and np.array_equal(s.frames, fr)
    np.testing.assert_allclose(s.poses[10001], rigid(10001 % 7), atol=1e-9)
    assert s.timestamps[10002] == pytest.approx(0.1 * 10002)


@pytest.mark.parametrize("compress", [False, True])
def test_itk_detached_data_file_name_with_spaces(tmp_path, compress):
    """ITK writes ``ElementDataFile = my scan.raw`` for a name with spaces."""
    fr = frames_uint8(T, 60, 50)
    img = sitk.GetImageFromArray(fr)
    img.SetSpacing((0.3, 0.2, 1.0))
    p = tmp_path / "my scan.mhd"
    sitk.WriteImage(img, str(p), useCompression=compress)
    assert b"ElementDataFile = my scan." in p.read_bytes()
    s = read_sweep(p)
    assert np.array_equal(s.frames, fr) and s.spacing == pytest.approx((0.3, 0.2)) and s.name == "my scan"


def test_metafile_data_file_pattern_is_refused_with_the_file_named(tmp_path):
    p = tmp_path / "pat.mhd"
    p.write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 5 6 3\nElementType = MET_UCHAR\n"
                  b"ElementDataFile = slice%03d.raw 1 3 1\n")
    with pytest.raises(FileFormatError, match="file list or pattern") as info:
        read_sweep(p, spacing=SP)
    assert "pat.mhd" in str(info.value)


# ---------------------------------------------------------------------------------------------
# PLUS NRRD
# ---------------------------------------------------------------------------------------------

def _plus_nrrd_header(*, type_, endian, encoding, data_file=None):
    lines = ["NRRD0004", "# Complete NRRD file format specification at:", "# http://teem.sourceforge.net/nrrd/format.html",
             "dimension: 3", f"encoding: {encoding}", f"endian: {endian}", "kinds: domain domain          list",
             f"sizes: {W} {H}                     {T}", "space dimension: 2", "space directions: (1,0) (0,1) none",
             "space origin: (0,0)", f"type: {type_}"]
    if data_file:
        lines.append(f"data file: {data_file}")
    lines += ["ultrasound image orientation:=MF", "ultrasound image type:=BRIGHTNESS"]
    for k, ff in enumerate(plus_fields(_poses(), SP)):
        lines += [f"Seq_Frame{k:04d}_{key}:={v}" for key, v in ff.items()] + [f"Seq_Frame{k:04d}_Status:=OK"]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("type_, endian, encoding, detached", [
    ("uint8", "little", "raw", False), ("unsigned char", "little", "gzip", False),
    ("unsigned short", "big", "raw", False), ("uint16", "big", "gz", True), ("uint8", "little", "raw", True),
])
def test_plus_nrrd_types_byte_order_and_detached_header(tmp_path, type_, endian, encoding, detached):
    fr = frames_uint8(T, H, W)
    arr = fr if "16" not in type_ and "short" not in type_ else fr.astype(np.uint16) * 257
    data = arr.astype(arr.dtype.newbyteorder(">" if endian == "big" else "<")).tobytes()
    if encoding != "raw":
        data = gzip.compress(data)
    if detached:
        p = tmp_path / "rec.igs.nhdr"
        p.write_text(_plus_nrrd_header(type_=type_, endian=endian, encoding=encoding, data_file="rec.data"))
        (tmp_path / "rec.data").write_bytes(data)
    else:
        p = tmp_path / "rec.igs.nrrd"
        p.write_bytes((_plus_nrrd_header(type_=type_, endian=endian, encoding=encoding) + "\n").encode() + data)
    s = read_sweep(p)
    assert s.meta["format"] == "plus-nrrd" and s.name == "rec"
    # 16-bit 0..65535 (x 257) comes back on the 0..255 scale: the 8-bit frames (to_bmode_scale)
    np.testing.assert_allclose(s.frames, fr, atol=1e-3)
    assert (s.meta.get("intensity") is None) == (arr.dtype == np.uint8)
    np.testing.assert_allclose(s.poses, _poses(), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Slicer sequences
# ---------------------------------------------------------------------------------------------

def _slicer_transforms(path, mats, name="Image_Reference"):
    """A linear transform sequence as vtkMRMLLinearTransformSequenceStorageNode writes it."""
    lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
             "CompressedData = False", f"DimSize = 0 0 {len(mats)}", "ElementSpacing = 1 1 1", "Offset = 0 0 0",
             "TransformMatrix = 1 0 0 0 1 0 0 0 1", "ElementType = MET_UCHAR", "Kinds = domain domain list"]
    for k, m in enumerate(mats):
        lines += [f"Seq_Frame{k:04d}_{name}Transform =" + " ".join(f"{v:.10g}" for v in m.ravel()) + " ",
                  f"Seq_Frame{k:04d}_{name}TransformStatus = OK", f"Seq_Frame{k:04d}_Timestamp = {0.05 * k:g}"]
    lines.append("ElementDataFile = LOCAL")
    path.write_text("\n".join(lines))  # Slicer writes no final newline
    return path


def test_slicer_colour_volume_sequence_is_read_grey_with_its_index_and_poses(tmp_path):
    """A vector volume sequence (RGB frames) as Slicer writes it: 5-D, component axis first, and
    ``axis 3 index values`` (the list axis counted without the component axis)."""
    rgb = np.random.default_rng(9).integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    hdr = ("NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\n"
           f"type: unsigned char\ndimension: 5\nspace: left-posterior-superior\nsizes: 3 {W} {H} 1 {T}\n"
           "space directions: none (0.3,0,0) (0,0.2,0) (0,0,1) none\nkinds: vector domain domain domain list\n"
           'labels: "" "" "" "" "time"\nendian: little\nencoding: gzip\nspace origin: (0,0,0)\n'
           "DataNodeClassName:=vtkMRMLVectorVolumeNode\naxis 3 index type:=numeric\n"
           "axis 3 index values:=0 0.05 0.1 0.15\n\n")
    p = tmp_path / "cam.seq.nrrd"
    p.write_bytes(hdr.encode() + gzip.compress(rgb.tobytes()))
    s = read_sweep(p)
    assert np.array_equal(s.frames, _grey(rgb)) and s.poses is None
    assert s.spacing == pytest.approx((0.3, 0.2))
    np.testing.assert_allclose(s.timestamps, [0, 0.05, 0.1, 0.15])
    # with a transform sequence (RAS, unit-spacing image as recorded from PLUS): world LPS = F T_i F p2s
    f4 = np.diag([-1.0, -1.0, 1.0, 1.0])
    mats = [f4 @ m @ f4 for m in _poses()]  # RAS to-parent matrices of the LPS poses below
    tp = _slicer_transforms(tmp_path / "cam_transforms.seq.mha", mats)
    s = read_sweep(p, transforms=tp)
    np.testing.assert_allclose(s.poses, _poses(), atol=1e-8)
    assert s.meta["world"] == "LPS"


def test_slicer_detached_seq_nhdr(tmp_path):
    """pynrrd / Slicer script-repository layout: ``test.seq.nhdr`` + ``data file: test.seq.raw.gz``."""
    fr = frames_uint8(T, H, W)
    hdr = ("NRRD0004\ntype: unsigned char\ndimension: 4\nspace: left-posterior-superior\n"
           f"sizes: {W} {H} 1 {T}\nspace directions: (-0.3,0,0) (0,-0.2,0) (0,0,1) none\n"
           'kinds: domain domain domain list\nlabels: "" "" "" "time"\nunits: "" "" "" "s"\nendian: little\n'
           "encoding: gzip\nspace origin: (1,2,3)\ndata file: test.seq.raw.gz\n"
           "DataNodeClassName:=vtkMRMLScalarVolumeNode\naxis 3 index type:=numeric\naxis 3 index values:=1 2 3 4\n")
    (tmp_path / "test.seq.nhdr").write_text(hdr)
    (tmp_path / "test.seq.raw.gz").write_bytes(gzip.compress(fr.tobytes()))
    s = read_sweep(tmp_path / "test.seq.nhdr")
    assert np.array_equal(s.frames, fr) and s.name == "test"
    np.testing.assert_allclose(s.timestamps, [1, 2, 3, 4])


# ---------------------------------------------------------------------------------------------
# TUS-REC
# ---------------------------------------------------------------------------------------------

def _calib(path):
    rows = np.vstack([np.diag([0.229, 0.220, 1, 1]), rigid(3)])
    path.write_text("\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n")  # as the baseline reads it
    return path


def test_tusrec_test_layout_frames_and_transfs_in_two_files(tmp_path):
    """TUS-REC's test / validation data: frames/SUB/SCAN.h5 ('frames') + transfs/SUB/SCAN.h5 ('tforms')."""
    cal = _calib(tmp_path / "calib_matrix.csv")
    fr = frames_uint8(T, 12, 16)
    tf = _poses().astype(np.float32)  # the challenge stores float32 transforms
    for sub in ("frames/000", "transfs/000"):
        (tmp_path / sub).mkdir(parents=True)
    with h5py.File(tmp_path / "frames/000/LH_rotation.h5", "w") as f:
        f.create_dataset("frames", data=fr, chunks=(1, 12, 16), compression="gzip")
    with h5py.File(tmp_path / "transfs/000/LH_rotation.h5", "w") as f:
        f["tforms"] = tf
    s = read_sweep(tmp_path / "frames/000/LH_rotation.h5", calibration=cal)
    assert np.array_equal(s.frames, fr) and s.meta["world"] == "camera"
    one_pixel = np.eye(4)
    one_pixel[:2, 3] = 0.229, 0.220  # TUS-REC's pixel coordinates start at 1
    np.testing.assert_allclose(s.poses, tf.astype(np.float64) @ rigid(3) @ one_pixel, atol=1e-5)
    assert s.meta["transforms"].endswith("LH_rotation.h5") and "transfs" in s.meta["transforms"]
    # a frames-only scan with no companion is untracked, and says so
    with h5py.File(tmp_path / "alone.h5", "w") as f:
        f["frames"] = fr
    u = read_sweep(tmp_path / "alone.h5", calibration=cal)
    assert u.poses is None and "untracked" in u.meta["note"] and u.spacing == pytest.approx((0.229, 0.220))
    # a companion that does not fit is refused, naming it
    with h5py.File(tmp_path / "transfs/000/LH_rotation.h5", "w") as f:
        f["tforms"] = tf[:-1]
    with pytest.raises(FileFormatError, match=r"'tforms' must be \(4, 4, 4\)") as info:
        read_sweep(tmp_path / "frames/000/LH_rotation.h5", calibration=cal)
    assert "transfs" in str(info.value)


def test_tusrec_transforms_only_file_is_refused_clearly(tmp_path):
    with h5py.File(tmp_path / "t.h5", "w") as f:
        f["tforms"] = _poses()
    with pytest.raises(FileFormatError, match="no dataset 'frames'") as info:
        read_sweep(tmp_path / "t.h5", calibration={"spacing": SP, "image_to_tool": np.eye(4)})
    assert "t.h5" in str(info.value)
    with pytest.raises(SweepError, match="calibration="):
        read_sweep(tmp_path / "t.h5")
