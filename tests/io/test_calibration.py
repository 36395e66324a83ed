"""Image -> Probe calibrations: PLUS device sets, Slicer / ITK transform files, plain matrices."""
from __future__ import annotations


import numpy as np
import pytest

from dc2core.errors import FileFormatError, SweepError
from dc2core.io import Calibration, read_calibration
from dc2core.io.calibration import DeviceSet, as_calibration, read_device_set
from mhafactory import PLUS_DATA, device_set_xml, rigid, sheared_calibration

REAL = PLUS_DATA / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"
F = np.diag([-1.0, -1.0, 1.0, 1.0])
REAL_MATRIX = np.array([[-0.0094, -0.0739, -0.0028, -103.5322], [0.0774, -0.0076, -0.0049, -43.1227],
                        [0.0046, -0.0032, 0.0760, -93.3], [0, 0, 0, 1]])


def _scale(cal):
    return np.diag([cal.spacing[0], cal.spacing[1], 1.0, 1.0])


def _check_decomposition(cal: Calibration, m: np.ndarray):
    np.testing.assert_allclose(cal.pixel_to_probe, m, atol=1e-12)
    assert cal.spacing == pytest.approx(tuple(np.linalg.norm(m[:3, :2], axis=0)), rel=1e-12)
    r = cal.rigid[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(cal.rigid[:3, 3], m[:3, 3], atol=1e-12)  # the rigid part keeps pixel (0, 0)
    px = np.array([[0, 0, 0, 1], [819, 0, 0, 1], [0, 615, 0, 1], [400, 300, 0, 1.0]]).T
    np.testing.assert_allclose(cal.rigid @ cal.image_affine @ _scale(cal) @ px, m @ px, atol=1e-9)
    p = cal.image_affine[:3, :3]
    np.testing.assert_allclose(p, p.T, atol=1e-12)  # the symmetric factor of the polar decomposition


def test_real_device_set_is_read_as_plus_applies_it():
    cal = read_calibration(REAL)
    assert (cal.from_frame, cal.to_frame) == ("Image", "Probe")
    _check_decomposition(cal, REAL_MATRIX)
    assert cal.spacing == pytest.approx((0.078104, 0.074359), abs=1e-6)
    assert not cal.is_rigid and cal.sweep_image_affine is not None
    sv = np.linalg.svd(REAL_MATRIX[:3, :3] / np.linalg.norm(REAL_MATRIX[:3, :3], axis=0), compute_uv=False)
    np.testing.assert_allclose(cal.singular_values, sv, atol=1e-12)
    assert 0.99 < sv.min() < sv.max() < 1.01  # not exactly a rotation, as fCal calibrations are
    nr = cal.non_rigidity((616, 820))
    corners = np.array([[0, 0, 0, 1], [819, 0, 0, 1], [0, 615, 0, 1], [819, 615, 0, 1.0]]).T
    disp = np.linalg.norm((REAL_MATRIX @ corners - cal.rigid @ _scale(cal) @ corners)[:3], axis=0).max()
    assert nr.max_corner_displacement_mm == pytest.approx(disp) and 0.3 < disp < 1.0  # "about a millimetre"
    names = {f"{f}To{t}" for f, t, _ in cal.transforms}
    assert names == {"PhantomToReference", "ImageToProbe"}  # the whole repository, as PLUS loads it
    assert cal.summary((616, 820))["max_corner_displacement_mm"] == pytest.approx(disp)


def test_inverse_direction_and_other_transforms(tmp_path):
    m = sheared_calibration()
    p = tmp_path / "inv.xml"
    p.write_text('<PlusConfiguration><CoordinateDefinitions>'
                 f'<Transform From="Probe" To="Image" Matrix="{" ".join(repr(float(v)) for v in np.linalg.inv(m).ravel())}"/>'
                 '</CoordinateDefinitions></PlusConfiguration>')
    _check_decomposition(read_calibration(p), m)
    q = device_set_xml(tmp_path / "d.xml", m, others=[("TransducerOriginPixel", "Image", np.eye(4))])
    cal = read_calibration(q, from_frame="transducerOriginPixel", to_frame="image")  # PLUS capitalises names
    assert cal.from_frame == "TransducerOriginPixel" and cal.spacing == (1.0, 1.0)


@pytest.mark.parametrize("text, words", [
    ('<PlusConfiguration><CoordinateDefinitions><Transform From="Phantom" To="Reference" '
     'Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"/></CoordinateDefinitions></PlusConfiguration>',
     "no ImageToProbe transform (or its inverse) in CoordinateDefinitions; found PhantomToReference"),
    ('<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" Matrix="1 0 0 0 0 1 0"/>'
     '</CoordinateDefinitions></PlusConfiguration>', "Matrix has 7 numbers, expected 16"),
    ('<PlusConfiguration><DataCollection/></PlusConfiguration>', "no <CoordinateDefinitions><Transform"),
    ('<PlusConfiguration><CoordinateDefinitions>', "not a valid XML device set"),
    ('<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" '
     'Matrix="0.1 0.05 0 0 0 0.1 0 0 0 0 0.1 0 0 0 0 1"/></CoordinateDefinitions></PlusConfiguration>',
     "is not rigid: with the pixel scale taken out"),
])
def test_bad_device_sets_name_the_file(tmp_path, text, words):
    p = tmp_path / "bad.xml"
    p.write_text(text)
    with pytest.raises((FileFormatError, SweepError)) as info:
        read_calibration(p)
    assert words in str(info.value) and "bad.xml" in str(info.value)


def test_slicer_tfm_known_answer(tmp_path):
    """A transform a Slicer user saved (discourse.slicer.org/t/displayed-transform-vs-tfm-content/270):
    the Transforms module showed this 'to parent' matrix; the .tfm holds inv(F M F) in LPS."""
    shown = np.array([[-0.12, -0.96, 0.26, 710], [0.99, -0.1, 0.1, 19], [-0.07, 0.27, 0.96, -58], [0, 0, 0, 1]])
    p = tmp_path / "LinearTransform.tfm"
    p.write_text("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
                 "Parameters: -0.12281062601468536 0.9902729990354874 0.06989222618721933 -0.9559259621663395 "
                 "-0.0968506562880039 -0.26898522478338405 -0.2598992353790456 -0.09944665326067206 "
                 "0.9609182640368552 -64.32660836989362 -696.1487386450094 -130.6846842169375\n"
                 "FixedParameters: 0 0 0\n")
    cal = read_calibration(p)
    np.testing.assert_allclose(cal.pixel_to_probe[:3, :3], shown[:3, :3], atol=0.006)  # shown to 2 decimals
    np.testing.assert_allclose(cal.pixel_to_probe[:3, 3], shown[:3, 3], atol=0.5)  # shown to 0 decimals
    txt = tmp_path / "same.txt"  # an ITK text transform named .txt is read as ITK, not as a plain matrix
    txt.write_text(p.read_text())
    np.testing.assert_allclose(read_calibration(txt).pixel_to_probe, cal.pixel_to_probe)


@pytest.mark.parametrize("suffix", [".h5", ".tfm", ".mat"])
def test_itk_files_written_by_simpleitk(tmp_path, suffix):
    sitk = pytest.importorskip("SimpleITK")
    m = sheared_calibration()
    t = np.linalg.inv(F @ m @ F)  # what Slicer writes for a node whose matrix to parent is m
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(tuple(t[:3, :3].ravel()))
    tx.SetTranslation(tuple(t[:3, 3]))
    tx.SetCenter((5.0, -3.0, 2.0))  # a centre is folded into the matrix by ITK; the map must not change
    tx.SetTranslation(tuple(t[:3, 3] - (np.eye(3) - t[:3, :3]) @ np.array([5.0, -3.0, 2.0])))
    p = tmp_path / f"ImageToProbe{suffix}"
    sitk.WriteTransform(tx, str(p))
    _check_decomposition(read_calibration(p), m)


def test_itk_nonlinear_is_refused(tmp_path):
    sitk = pytest.importorskip("SimpleITK")
    tx = sitk.BSplineTransform(3)
    p = tmp_path / "b.h5"
    sitk.WriteTransform(tx, str(p))
    with pytest.raises(FileFormatError, match="not linear"):
        read_calibration(p)


@pytest.mark.parametrize("layout", ["rows", "commas", "three_rows", "one_line"])
def test_plain_text_matrix(tmp_path, layout):
    m = sheared_calibration()
    rows = m if layout != "three_rows" else m[:3]
    sep = ", " if layout == "commas" else " "
    text = "# ImageToProbe, pixels -> mm\n" + "\n".join(sep.join(repr(float(v)) for v in r) for r in rows)
    if layout == "one_line":
        text = " ".join(repr(float(v)) for v in m.ravel())
    p = tmp_path / "cal.txt"
    p.write_text(text + "\n")
    _check_decomposition(read_calibration(p), m)


def test_tusrec_csv_is_a_calibration_too(tmp_path):
    """TUS-REC's pixel coordinates start at 1 (its baseline's reference_image_points: linspace(1, W)
    for x = column, linspace(1, H) for y = row): DC2's 0-based pixel (col, row) is TUS-REC's
    (col + 1, row + 1), so DC2's image frame is TUS-REC's shifted by one pixel (sx, sy) mm."""
    i2t = rigid(3)
    scale = np.diag([0.229, 0.22, 1, 1])
    p = tmp_path / "calib_matrix.csv"
    p.write_text("\n".join(",".join(repr(float(v)) for v in r) for r in np.vstack([scale, i2t])) + "\n")
    cal = read_calibration(p)
    assert cal.spacing == pytest.approx((0.229, 0.22)) and cal.is_rigid
    cols, rows = np.meshgrid(np.arange(7.0), np.arange(5.0))
    dc2 = np.stack([cols.ravel(), rows.ravel(), 0 * cols.ravel(), 1 + 0 * cols.ravel()])
    np.testing.assert_allclose(cal.pixel_to_probe @ dc2, i2t @ scale @ (dc2 + [[1], [1], [0], [0]]), atol=1e-12)
    shift = np.eye(4)
    shift[:2, 3] = 0.229, 0.22
    np.testing.assert_allclose(cal.rigid, i2t @ shift, atol=1e-12)
    d = as_calibration({"spacing": (0.229, 0.22), "image_to_tool": i2t})  # the same calibration as a dict
    np.testing.assert_allclose(d.pixel_to_probe, cal.pixel_to_probe, atol=1e-12)
    with pytest.raises(SweepError, match="image_to_tool must be a 4x4 matrix"):
        as_calibration({"spacing": (0.229, 0.22), "image_to_tool": np.eye(3)}, path=p)


def test_device_set_chain_of_coordinate_definitions(tmp_path):
    """No ImageToProbe, but ImageToTransducer + ProbeToTransducer (used inverted): the product along
    the path, as PLUS's repository finds it; a loop-closing transform is not used (PLUS refuses it)."""
    i2t = np.diag([0.3, 0.25, 0.3, 1.0])
    i2t[:2, 3] = [-24.0, 3.0]
    t2p = rigid(4)
    q = device_set_xml(tmp_path / "d.xml", None, others=[
        ("Image", "Transducer", i2t), ("Probe", "Transducer", np.linalg.inv(t2p)), ("Probe", "Reference", rigid(5)),
        ("Transducer", "Reference", rigid(6))])  # the last closes a loop
    cal = read_calibration(q)
    assert (cal.from_frame, cal.to_frame) == ("Image", "Probe") and cal.persistent
    _check_decomposition(cal, t2p @ i2t)
    assert [f"{f}To{t}" for f, t, _ in cal.transforms] == ["ImageToTransducer", "ProbeToTransducer",
                                                           "ProbeToReference", "TransducerToReference"]
    ds = read_device_set(q)
    assert isinstance(ds, DeviceSet) and ds.links("image", "probe") and ds.tree() == [0, 1, 2]
    _check_decomposition(ds.calibration(), t2p @ i2t)
    only = device_set_xml(tmp_path / "o.xml", None, others=[("Transducer", "Probe", t2p)])
    ds = as_calibration(only, device_set_ok=True)  # what the PLUS reader takes: the recording links Image
    assert isinstance(ds, DeviceSet) and not ds.links() and ds.source == str(only)
    assert ds.summary()["transforms"] == ["TransducerToProbe"]
    with pytest.raises(FileFormatError, match="no chain of them links Image to Probe"):
        as_calibration(ds)  # anything but a PLUS recording needs the Image -> Probe
    with pytest.raises(FileFormatError, match="not a PLUS device-set XML") as info:
        (tmp_path / "m.txt").write_text(" ".join(repr(float(v)) for v in rigid(1).ravel()))
        read_device_set(tmp_path / "m.txt")
    assert "m.txt" in str(info.value)
    assert not read_calibration(tmp_path / "m.txt").persistent  # a single matrix: the caller's, not PLUS's


@pytest.mark.parametrize("content, words", [
    ("1 2 3\n", "8 numeric rows"),
    ("", "empty calibration file"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row"),
])
def test_bad_text_matrices(tmp_path, content, words):
    p = tmp_path / "m.txt"
    p.write_text(content)
    with pytest.raises(FileFormatError, match=words):
        read_calibration(p)
    with pytest.raises(FileFormatError, match="not found"):
        read_calibration(tmp_path / "nothere.xml")


def test_left_handed_calibration_flips_only_the_elevation_axis():
    m = sheared_calibration()
    m[:3, 2] *= -1  # left-handed: PLUS does not care (pixels have z = 0), the rigid pose must
    cal = Calibration(m)
    assert cal.elevation_flipped and np.linalg.det(cal.rigid[:3, :3]) == pytest.approx(1.0)
    px = np.array([[0, 0, 0, 1], [300, 0, 0, 1], [0, 200, 0, 1.0]]).T
    np.testing.assert_allclose(cal.rigid @ cal.image_affine @ _scale(cal) @ px, m @ px, atol=1e-9)


def test_from_rigid_and_rigid_calibrations_have_no_image_affine():
    cal = Calibration.from_rigid(rigid(2), (0.2, 0.3))
    assert cal.is_rigid and cal.sweep_image_affine is None and cal.spacing == pytest.approx((0.2, 0.3))
    np.testing.assert_allclose(cal.rigid, rigid(2), atol=1e-12)
    with pytest.raises(SweepError, match="not rigid"):
        Calibration.from_rigid(sheared_calibration(spacing=(1, 1)), (0.2, 0.3))
