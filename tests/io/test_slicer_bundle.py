"""Saved Slicer scenes (``.mrb`` bundles, ``.mrml`` + data): the checks that need no Slicer.

The MRML here is written in the layout slicer-core's ``vtkMRMLScene::WriteToMRB`` writes (checked
in tests/slicer/test_slicer_scene_files.py, which reads Slicer's own files against Slicer's answer):
``<MRML>`` with one element per node, ``references="storage:ID;transform:ID;"``, storage nodes
with ``fileName="Data/..."``, a ``SequenceBrowser`` with ``sequenceNodeRefK`` / ``dataNodeRefK``.
"""
from __future__ import annotations

import zipfile

import numpy as np
import pytest

from dc2core.cli import main
from dc2core.errors import FileFormatError, SweepError
from dc2core.io import read_sweep
from dc2core.simulate.imu import rotation_about
from test_slicer_scene import CAL, F, PROBE, SP, T, TRUTH, _frames, _image_sequence, _slicer_transform_file, \
    _transform_sequence

IMAGE_SEQ = "Image_Image-Sequence"


def _mrml(nodes):
    return '<?xml version="1.0" encoding="UTF-8"?>\n<MRML version="Slicer4.4.0">\n' + "\n".join(nodes) + "\n</MRML>\n"


def write_scene(folder, *, calibration=True, browser=True, grid=False, real_geometry=False, missing=None, two=False,
                cal_in_mrml="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"):
    """A SlicerIGT scene as Slicer saves it into ``folder`` (``scene.mrml`` + ``Data/``): Image_Image
    (sequence) under ImageToProbe (fixed, .h5; left out with ``calibration=False``) under
    ProbeToReference (recorded). ``cal_in_mrml``: ImageToProbe's ``matrixTransformToParent`` in the
    MRML (None: no such attribute); the .h5 wins over it, as in Slicer."""
    data = folder / "Data"
    data.mkdir(parents=True)
    dirs = "(-0.3,0,0) (0,-0.25,0) (0,0,1)" if real_geometry else "(-1,0,0) (0,-1,0) (0,0,1)"
    _image_sequence(data / f"{IMAGE_SEQ}.seq.nrrd", _frames(), directions=dirs)
    _transform_sequence(data / "ProbeToReference-Sequence.seq.mha", "ProbeToReference-Sequence", PROBE)
    _slicer_transform_file(data / "ImageToProbe.h5", CAL)
    parent = "vtkMRMLLinearTransformNode1" if calibration else "vtkMRMLLinearTransformNode2"
    if grid:
        parent = "vtkMRMLGridTransformNode1"
    idx = ";".join(f"vtkMRMLScalarVolumeNode{k + 2}:{0.05 * k:.3f}" for k in range(T))
    tidx = ";".join(f"vtkMRMLLinearTransformNode{k + 3}:{0.05 * k:.3f}" for k in range(T))
    nodes = [
        '<LinearTransform id="vtkMRMLLinearTransformNode1" name="ImageToProbe" '
        'references="storage:vtkMRMLTransformStorageNode1;transform:vtkMRMLLinearTransformNode2;"'
        + ("" if cal_in_mrml is None else f' matrixTransformToParent="{cal_in_mrml}"') + '></LinearTransform>',
        '<LinearTransform id="vtkMRMLLinearTransformNode2" name="ProbeToReference" '
        'matrixTransformToParent="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"></LinearTransform>',
        '<GridTransform id="vtkMRMLGridTransformNode1" name="Warp" '
        'references="transform:vtkMRMLLinearTransformNode2;"></GridTransform>',
        f'<Volume id="vtkMRMLScalarVolumeNode1" name="Image_Image" references="transform:{parent};" '
        'spacing="1 1 1" origin="0 0 0"></Volume>',
        f'<Sequence id="vtkMRMLSequenceNode1" name="{IMAGE_SEQ}" attributes="DataNodeClassName:vtkMRMLScalarVolumeNode" '
        f'references="storage:vtkMRMLVolumeSequenceStorageNode1;" indexName="time" indexUnit="s" indexType="numeric" '
        f'numericIndexValueTolerance="0.001" indexValues="{idx}"></Sequence>',
        '<Sequence id="vtkMRMLSequenceNode2" name="ProbeToReference-Sequence" '
        'attributes="DataNodeClassName:vtkMRMLLinearTransformNode" '
        'references="storage:vtkMRMLLinearTransformSequenceStorageNode1;" indexType="numeric" '
        f'indexValues="{tidx}"></Sequence>',
        '<TransformStorage id="vtkMRMLTransformStorageNode1" fileName="Data/ImageToProbe.h5"></TransformStorage>',
        f'<VolumeSequenceStorage id="vtkMRMLVolumeSequenceStorageNode1" fileName="Data/{missing or IMAGE_SEQ + ".seq.nrrd"}">'
        '</VolumeSequenceStorage>',
        '<LinearTransformSequenceStorage id="vtkMRMLLinearTransformSequenceStorageNode1" '
        'fileName="Data/ProbeToReference-Sequence.seq.mha"></LinearTransformSequenceStorage>',
    ]
    if two:  # a second image sequence of the session (a webcam), played by no browser
        _image_sequence(data / "Webcam-Sequence.seq.nrrd", _frames(3, 6, 8))
        nodes += ['<Sequence id="vtkMRMLSequenceNode3" name="Webcam-Sequence" '
                  'attributes="DataNodeClassName:vtkMRMLVectorVolumeNode" '
                  'references="storage:vtkMRMLVolumeSequenceStorageNode2;"></Sequence>',
                  '<VolumeSequenceStorage id="vtkMRMLVolumeSequenceStorageNode2" fileName="Data/Webcam-Sequence.seq.nrrd">'
                  '</VolumeSequenceStorage>']
    if browser:
        nodes.append('<SequenceBrowser id="vtkMRMLSequenceBrowserNode1" name="Recording" references="dataNodeRef0:'
                     'vtkMRMLScalarVolumeNode1;dataNodeRef1:vtkMRMLLinearTransformNode2;sequenceNodeRef0:'
                     'vtkMRMLSequenceNode1;sequenceNodeRef1:vtkMRMLSequenceNode2;" virtualNodePostfixes="0 1">'
                     '</SequenceBrowser>')
    mrml = folder / "scene.mrml"
    mrml.write_text(_mrml(nodes))
    return mrml


def bundle(folder, mrml, name="rec.mrb", extra=()):
    """Zip a scene folder as Slicer does (NAME/NAME.mrml, NAME/Data/...)."""
    mrb = folder / name
    with zipfile.ZipFile(mrb, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(mrml.parent.rglob("*")):
            if f.is_file():
                zf.write(f, "rec/" + f.relative_to(mrml.parent).as_posix())
        for arc, text in extra:
            zf.writestr(arc, text)
    return mrb


def test_a_scene_places_the_frames_through_its_fixed_and_recorded_transforms(tmp_path):
    mrml = write_scene(tmp_path / "s")
    for path in (mrml, bundle(tmp_path, mrml)):
        s = read_sweep(path, masks=None)
        np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
        assert s.spacing == pytest.approx(SP) and s.meta["pose_source"] == "ImageToProbe <- ProbeToReference"
        np.testing.assert_allclose(s.timestamps, 0.05 * np.arange(T))
        assert s.meta["image_sequence"] == IMAGE_SEQ and s.meta["world"] == "LPS"
    assert s.name == "rec"


def test_the_missing_calibration_is_refused_and_calibration_supplies_it(tmp_path):
    mrml = write_scene(tmp_path / "s", calibration=False)
    with pytest.raises(SweepError, match="directly under the recorded ProbeToReference.*--calibration FILE"):
        read_sweep(mrml, masks=None)
    cal = _slicer_transform_file(tmp_path / "cal.h5", CAL)
    s = read_sweep(mrml, masks=None, calibration=cal)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    with pytest.raises(SweepError, match="already holds the fixed transform.*ImageToProbe"):
        read_sweep(write_scene(tmp_path / "s2"), masks=None, calibration=cal)


def test_untracked_scenes_and_non_linear_transforms(tmp_path, capsys):
    mrml = write_scene(tmp_path / "a", browser=False)
    with pytest.raises(SweepError, match="no sequence browser in the scene plays the image sequence"):
        read_sweep(mrml, masks=None)
    s = read_sweep(mrml, masks=None, tracking="optional")  # sensorless work reads the images alone
    assert s.poses is None and s.n_frames == T and "no sequence browser" in s.meta["tracking_unusable"]
    with pytest.raises(SweepError, match="'Warp' above the image is not linear"):
        read_sweep(write_scene(tmp_path / "b", grid=True), masks=None)
    out = tmp_path / "out"
    rc = main(["compound", str(mrml), "--out", str(out), "--no-segmentation", "--progress-format", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists() and str(mrml) in err and "no sequence browser" in err


def test_hostile_or_broken_bundles_are_refused_naming_the_file(tmp_path):
    mrml = write_scene(tmp_path / "s")
    evil = bundle(tmp_path, mrml, "evil.mrb", extra=[("../outside.txt", "x")])
    with pytest.raises(FileFormatError, match="evil.mrb.*points outside the bundle"):
        read_sweep(evil, masks=None)
    assert not (tmp_path / "outside.txt").exists()
    fake = tmp_path / "fake.mrb"
    fake.write_text("not a zip")
    with pytest.raises(FileFormatError, match="fake.mrb.*not a zip"):
        read_sweep(fake, masks=None)
    empty = tmp_path / "empty.mrb"
    with zipfile.ZipFile(empty, "w") as zf:
        zf.writestr("rec/Data/x.txt", "x")
    with pytest.raises(FileFormatError, match="holds no .mrml scene"):
        read_sweep(empty, masks=None)
    outside = tmp_path / "o"
    write_scene(outside, missing="../../../../etc/passwd")
    with pytest.raises(FileFormatError, match="lies outside the bundle"):
        read_sweep(bundle(tmp_path, outside / "scene.mrml", "o.mrb"), masks=None)
    gone = write_scene(tmp_path / "g", missing="Gone.seq.nrrd")
    with pytest.raises(FileFormatError, match="'Data/Gone.seq.nrrd' of 'Image_Image-Sequence' is not in the scene"):
        read_sweep(gone, masks=None)
    bad = tmp_path / "bad.mrml"
    bad.write_text("<MRML><Volume id='x'")
    with pytest.raises(FileFormatError, match="bad.mrml.*cannot read the scene's MRML"):
        read_sweep(bad, masks=None)
    with pytest.raises(SweepError, match="scene_image= chooses an image sequence"):
        read_sweep(tmp_path / "s" / "Data" / f"{IMAGE_SEQ}.seq.nrrd", masks=None, scene_image="x")
    with pytest.raises(SweepError, match="no image sequence named 'Nope'; it has: Image_Image-Sequence"):
        read_sweep(mrml, masks=None, scene_image="Nope")


def test_batch_lists_bundles_and_takes_the_scene_image_column(tmp_path):
    import json

    from dc2core.batch import list_cases, run_batch
    from dc2core.estimators import LinearMotion
    from dc2core.options import Options

    mrb = bundle(tmp_path, write_scene(tmp_path / "s", two=True))
    bundled, folder = list_cases(tmp_path)  # the bundle is a case, and so is the folder it was zipped from
    assert bundled["case"] == "rec" and bundled["input"] == str(mrb)
    assert folder["case"] == "s" and folder["input"] == str(tmp_path / "s" / "scene.mrml")
    (tmp_path / "m.csv").write_text(f"case,path,scene_image\nchosen,rec.mrb,{IMAGE_SEQ}\nunchosen,rec.mrb,\n")
    model = LinearMotion(np.array([0, 0, 0.5, 0, 0, 0.0])).save(tmp_path / "lin.json")
    s = run_batch(tmp_path / "m.csv", tmp_path / "out", progress_format="none",
                  options=Options(model=str(model), segmentation="none"))
    assert (s["ok"], s["failed"]) == (1, 1)
    rep = json.loads((tmp_path / "out" / "chosen" / "report.json").read_text())
    assert rep["pixel_spacing_mm"] == pytest.approx(SP) and "metrics_vs_tracking" in rep
    failed = (tmp_path / "out" / "manifest.csv").read_text().splitlines()[2]
    assert "2 image sequences" in failed and "--scene-image" in failed


def test_batch_lists_scenes_saved_to_folders(tmp_path):
    from dc2core.batch import list_cases

    write_scene(tmp_path / "patient1")  # patient1/scene.mrml + patient1/Data/
    (tmp_path / "frames").mkdir()  # a folder without a scene is not a case
    (tmp_path / "frames" / "a.png").write_bytes(b"")
    two = write_scene(tmp_path / "two")
    (two.parent / "copy.mrml").write_text(two.read_text())  # two scenes in one folder: which one is not guessed
    (case,) = list_cases(tmp_path)
    assert case["case"] == "patient1" and case["input"] == str(tmp_path / "patient1" / "scene.mrml")
    s = read_sweep(case["input"], masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)


def test_url_encoded_file_names_are_read_as_slicer_writes_them(tmp_path):
    # Slicer writes a storage node's fileName URL-encoded: a space as %20, a '%' as %25
    mrml = write_scene(tmp_path / "s")
    data = mrml.parent / "Data"
    (data / f"{IMAGE_SEQ}.seq.nrrd").rename(data / "Image 50% Image-Sequence.seq.nrrd")
    mrml.write_text(mrml.read_text().replace(f'fileName="Data/{IMAGE_SEQ}.seq.nrrd"',
                                             'fileName="Data/Image%2050%25%20Image-Sequence.seq.nrrd"'))
    for path in (mrml, bundle(tmp_path, mrml)):
        np.testing.assert_allclose(read_sweep(path, masks=None).poses, TRUTH, atol=1e-6)


def test_errors_in_a_bundle_member_name_the_bundle_and_the_member(tmp_path):
    mrml = write_scene(tmp_path / "s")
    (mrml.parent / "Data" / "ImageToProbe.h5").write_bytes(b"not a transform")
    mrb = bundle(tmp_path, mrml)
    with pytest.raises(FileFormatError) as e:
        read_sweep(mrb, masks=None)
    assert str(e.value).startswith(f"{mrb}: Data/ImageToProbe.h5 (in the bundle): ") and e.value.path == mrb
    assert "dc2-mrb-" not in str(e.value)  # not the temporary folder it was unpacked into


def test_generic_transform_nodes_video_sequences_and_deleted_proxies(tmp_path):
    import SimpleITK as sitk

    # a generic <Transform> (a registration's output) is used when its file is linear, refused when it warps
    mrml = write_scene(tmp_path / "a")
    text = mrml.read_text().replace('<LinearTransform id="vtkMRMLLinearTransformNode1"',
                                    '<Transform id="vtkMRMLLinearTransformNode1"', 1)
    text = text.replace('matrixTransformToParent="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"></LinearTransform>',
                        'matrixTransformToParent="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"></Transform>', 1)
    mrml.write_text(text)
    np.testing.assert_allclose(read_sweep(mrml, masks=None).poses, TRUTH, atol=1e-6)
    sitk.WriteTransform(sitk.BSplineTransform(3), str(mrml.parent / "Data" / "ImageToProbe.h5"))
    with pytest.raises(SweepError, match="'ImageToProbe' above the image is not linear"):
        read_sweep(mrml, masks=None)
    # an OpenIGTLink VIDEO recording (compressed frames) is named as what it is
    mrml = write_scene(tmp_path / "b")
    mrml.write_text(mrml.read_text().replace("DataNodeClassName:vtkMRMLScalarVolumeNode",
                                             "DataNodeClassName:vtkMRMLStreamingVolumeNode"))
    with pytest.raises(SweepError, match=f"image sequence '{IMAGE_SEQ}' holds compressed video frames"):
        read_sweep(mrml, masks=None)
    # the browser plays the image sequence but its proxy node was deleted: untracked, saying so
    mrml = write_scene(tmp_path / "c")
    mrml.write_text(mrml.read_text().replace("dataNodeRef0:vtkMRMLScalarVolumeNode1;", ""))
    with pytest.raises(SweepError, match="browser 'Recording' that plays the image sequence has no proxy node"):
        read_sweep(mrml, masks=None)
    assert read_sweep(mrml, masks=None, tracking="optional").poses is None


def test_an_older_scene_naming_the_browser_role_root_node_ref_reads_the_same(tmp_path):
    mrml = write_scene(tmp_path / "s")
    mrml.write_text(mrml.read_text().replace("sequenceNodeRef0:", "rootNodeRef0:").replace("sequenceNodeRef1:",
                                                                                          "rootNodeRef1:"))
    np.testing.assert_allclose(read_sweep(mrml, masks=None).poses, TRUTH, atol=1e-6)


def test_a_fixed_transform_whose_file_is_missing_falls_back_to_the_mrml_matrix_as_slicer_does(tmp_path):
    """Slicer writes a linear transform's matrix into the MRML beside its .h5 and keeps that matrix
    when the file cannot be read (checked with slicer-core: vtkMRMLScene::Connect reports the error,
    the node holds the MRML's matrix). DC2 does the same, and says so; without the matrix it refuses."""
    text = "  ".join(" ".join(f"{v:.17g}" for v in row) for row in CAL)  # as Slicer writes it: rows, 2 spaces
    mrml = write_scene(tmp_path / "s", cal_in_mrml=text)
    (tmp_path / "s" / "Data" / "ImageToProbe.h5").unlink()
    s = read_sweep(mrml, masks=None)
    np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)
    (w,) = s.meta["read_warnings"]
    assert "'Data/ImageToProbe.h5' of 'ImageToProbe' is not in the scene folder" in w and "saved in the MRML" in w
    mrb = bundle(tmp_path, mrml)
    np.testing.assert_allclose(read_sweep(mrb, masks=None).poses, TRUTH, atol=1e-6)
    bare = write_scene(tmp_path / "n", cal_in_mrml=None)
    (tmp_path / "n" / "Data" / "ImageToProbe.h5").unlink()
    with pytest.raises(FileFormatError, match="'Data/ImageToProbe.h5' of 'ImageToProbe' is not in the scene folder"):
        read_sweep(bare, masks=None)
    singular = write_scene(tmp_path / "z", cal_in_mrml=" ".join(["0"] * 16))
    (tmp_path / "z" / "Data" / "ImageToProbe.h5").unlink()
    with pytest.raises(FileFormatError, match="matrixTransformToParent of 'ImageToProbe' is not an invertible"):
        read_sweep(singular, masks=None)


def with_orientation_sensor(mrml, *, mirror=False):
    """``mrml``'s recording with an IMU on the probe too, as SlicerIGT records one that PLUS streams
    over OpenIGTLink: an ``OrientationSensorToTracker`` transform node, its sequence at 40 Hz (the
    images are at 20 Hz) in the same browser. Its readings: the sensor's earth frame from the
    sensor, askew on the probe (``E R M^T``, with ``R`` the probe's orientation)."""
    from test_slicer_scene import _probe_to_reference

    mount, earth = rotation_about([0.2, 1.0, -0.3], 41.0), rotation_about([1.0, -0.4, 0.2], 63.0)
    mats = []
    for j in range(2 * T - 1):
        m = np.eye(4)
        m[:3, :3] = earth @ _probe_to_reference(j / 2)[:3, :3] @ mount.T
        if mirror and j == 4:
            m[:3, 2] *= -1
        mats.append(m)
    _transform_sequence(mrml.parent / "Data" / "OrientationSensorToTracker-Sequence.seq.mha", "OrientationSensorToTracker",
                        mats, times=[0.025 * j for j in range(2 * T - 1)])
    text = mrml.read_text()
    text = text.replace("</MRML>", "\n".join([
        '<LinearTransform id="vtkMRMLLinearTransformNode9" name="OrientationSensorToTracker"></LinearTransform>',
        '<Sequence id="vtkMRMLSequenceNode9" name="OrientationSensorToTracker-Sequence" '
        'attributes="DataNodeClassName:vtkMRMLLinearTransformNode" '
        'references="storage:vtkMRMLLinearTransformSequenceStorageNode9;" indexType="numeric"></Sequence>',
        '<LinearTransformSequenceStorage id="vtkMRMLLinearTransformSequenceStorageNode9" '
        'fileName="Data/OrientationSensorToTracker-Sequence.seq.mha"></LinearTransformSequenceStorage>', "</MRML>"]))
    text = text.replace('sequenceNodeRef1:vtkMRMLSequenceNode2;', 'sequenceNodeRef1:vtkMRMLSequenceNode2;'
                        'dataNodeRef2:vtkMRMLLinearTransformNode9;sequenceNodeRef2:vtkMRMLSequenceNode9;')
    mrml.write_text(text)
    return mrml


def test_an_orientation_sensor_recorded_in_the_scene_gives_the_sweep_angle(tmp_path):
    from dc2core.pipeline import sensor_sweep_angle
    from dc2core.report import sweep_angle_deg

    mrml = with_orientation_sensor(write_scene(tmp_path / "s"))
    for path in (mrml, bundle(tmp_path, mrml)):
        s = read_sweep(path, masks=None, orientation_sensor="OrientationSensorToTracker")
        np.testing.assert_allclose(s.poses, TRUTH, atol=1e-6)  # the image's tracking as before
        angle, span, _ = sensor_sweep_angle(s)
        assert span == (0, T - 1) and angle == pytest.approx(sweep_angle_deg(TRUTH), abs=1e-4)
    s = read_sweep(mrml, masks=None, orientation_sensor="OrientationSensorToTracker-Sequence")  # its sequence's name
    assert s.meta["orientation_sensor"]["ok"].all()
    with pytest.raises(SweepError, match=r"'Recording' records no such transform \(it records: ProbeToReference, "
                                         r"OrientationSensorToTracker\)"):
        read_sweep(mrml, masks=None, orientation_sensor="GyroToTracker")
    bad = with_orientation_sensor(write_scene(tmp_path / "m"), mirror=True)
    with pytest.raises(SweepError, match="is not a rotation"):
        read_sweep(bad, masks=None, orientation_sensor="OrientationSensorToTracker")
    with pytest.raises(SweepError, match="no sequence browser plays the image sequence"):
        read_sweep(write_scene(tmp_path / "n", browser=False), masks=None, tracking="optional",
                   orientation_sensor="OrientationSensorToTracker")
