"""SlicerDC2.py's own logic (SlicerDC2Logic) on a SlicerIGT scene, in a Python with Kitware's slicer-core wheel.

Run by ``tests/slicer/test_slicer_mrml.py`` with the interpreter ``DC2_SLICER_PY`` names (not by pytest
itself: slicer-core lives in its own venv). slicer-core holds Slicer's MRML scene and the Sequences and
Segmentations logics, but no Qt and no application, while SlicerDC2.py imports Qt, the scripted-module
base classes and the parameter-node wrapper at its top. Those GUI-only names are stood in for here
(they are not called by the logic), ``slicer.app.temporaryPath`` is this test's folder and
``slicer.modules.sequences.logic()`` a real ``vtkSlicerSequencesLogic``; every node, the browser and
its proxy nodes are slicer-core's, and dc2core is the real one (no mock). The end-to-end test runs
the ``dc2`` child the module starts, with ``DC2_PYTHON`` (a Python with dc2core and torch).

The scene is what a SlicerIGT user records from PLUS: ``Image_Reference`` frames with the 1 x 1 mm
geometry OpenIGTLink gives PLUS images, under a static ``ImageToProbe`` calibration (the pixel scale)
under the recorded ``ProbeToReference`` (a sequence in the browser) under a static ``ReferenceToRAS``.
"""
import os
import shutil
import sys
import tempfile
import types
import unittest
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "SlicerDC2"))

import slicer  # noqa: E402
import vtk  # noqa: E402


def _stub(name, **attrs):
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    sys.modules[name] = module


class _GuiOnly:  # Slicer's scripted-module base classes: the logic calls none of their methods here
    def __init__(self, *args, **kwargs):
        pass


_stub("qt")
_stub("slicer.i18n", tr=lambda text: text, translate=lambda context, text: text)
_stub("slicer.parameterNodeWrapper", Choice=lambda *a, **k: None, WithinRange=lambda *a, **k: None,
      parameterNodeWrapper=lambda cls: cls)
_stub("slicer.ScriptedLoadableModule", ScriptedLoadableModule=_GuiOnly, ScriptedLoadableModuleLogic=_GuiOnly,
      ScriptedLoadableModuleTest=_GuiOnly, ScriptedLoadableModuleWidget=_GuiOnly)

import SlicerDC2  # noqa: E402
from dc2core.errors import SweepError  # noqa: E402
from SlicerDC2Lib import nodes, results  # noqa: E402

F = np.diag([-1.0, -1.0, 1.0, 1.0])
SP = (0.3, 0.25)
T, H, W = 10, 48, 48  # 12 mm deep at 0.25 mm
ROW, COL = 24, 22  # the disc's centre pixel


def _rigid(ax, ay, az, t):
    a = np.deg2rad([ax, ay, az])
    cx, cy, cz = np.cos(a)
    sx, sy, sz = np.sin(a)
    m = np.eye(4)
    m[:3, :3] = (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
                 @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))
    m[:3, 3] = t
    return m


CAL = _rigid(0, 8, 87, [-4.0, 2.0, 1.0]) @ np.diag([SP[0], SP[1], 1.0, 1.0])  # ImageToProbe: pixels -> probe mm
REF = _rigid(0, 0, 180, [100.0, 20.0, -30.0])  # ReferenceToRAS
PROBE = [_rigid(1.0 * t, -0.5 * t, 2.0, [5.0 + 0.1 * t, -2.0, 40.0 + 0.7 * t]) for t in range(T)]


class SlicerDC2LogicOnASlicerIGTScene(unittest.TestCase):
    def setUp(self):
        self.tmp = Path(tempfile.mkdtemp(prefix="SlicerDC2-module-"))
        self.scene = slicer.vtkMRMLScene()
        self.sequences = slicer.vtkSlicerSequencesLogic()
        self.sequences.SetMRMLScene(self.scene)
        slicer.mrmlScene = self.scene
        slicer.app = types.SimpleNamespace(temporaryPath=str(self.tmp))
        slicer.modules = types.SimpleNamespace(sequences=types.SimpleNamespace(logic=lambda: self.sequences))
        self.logic = SlicerDC2.SlicerDC2Logic()

    def tearDown(self):
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _recording(self, *, calibrated=True, cal=CAL):
        """Image and mask browsers; the images' proxy under [ImageToProbe under] ProbeToReference."""
        yy, xx = np.mgrid[0:H, 0:W]
        disc = (yy - ROW) ** 2 + (xx - COL) ** 2 <= 8 ** 2
        images = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "Image_Reference-Sequence")
        masks = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "Mask-Sequence")
        tracker = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "ProbeToReference-Sequence")
        for t in range(T):
            value = f"{0.05 * t:g}"
            frame = np.full((1, H, W), 50 + 5 * (t % 2), np.uint8)
            frame[0][disc] = 220
            v = slicer.vtkMRMLScalarVolumeNode()  # 1 x 1 mm, identity IJKToRAS: as OpenIGTLink delivers PLUS's
            slicer.util.updateVolumeFromArray(v, frame)
            images.SetDataNodeAtValue(v, value)
            m = slicer.vtkMRMLLabelMapVolumeNode()
            slicer.util.updateVolumeFromArray(m, disc.astype(np.uint8)[None])
            masks.SetDataNodeAtValue(m, value)
            x = slicer.vtkMRMLLinearTransformNode()
            x.SetMatrixTransformToParent(nodes.numpy_to_matrix(PROBE[t]))
            tracker.SetDataNodeAtValue(x, value)
        browser = self.scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Image_Reference")
        nodes._set_primary(browser, images)
        browser.AddSynchronizedSequenceNodeID(tracker.GetID())
        mask_browser = self.scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Mask")
        nodes._set_primary(mask_browser, masks)
        for b in (browser, mask_browser):
            self.sequences.UpdateProxyNodesFromSequences(b)
        proxy, probe = browser.GetProxyNode(images), browser.GetProxyNode(tracker)
        ref = self.scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "ReferenceToRAS")
        ref.SetMatrixTransformToParent(nodes.numpy_to_matrix(REF))
        probe.SetAndObserveTransformNodeID(ref.GetID())
        if calibrated:
            node = self.scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "ImageToProbe")
            node.SetMatrixTransformToParent(nodes.numpy_to_matrix(cal))
            node.SetAndObserveTransformNodeID(probe.GetID())
            proxy.SetAndObserveTransformNodeID(node.GetID())
        else:
            proxy.SetAndObserveTransformNodeID(probe.GetID())
        browser.SetSelectedItemNumber(3)
        return browser, mask_browser, images

    def _params(self, **fields):
        p = dict(inputNode=None, inputFile=None, maskNode=None, modelFile=None, calibrationFile=None, pixelSpacing=0.0,
                 voxelSize=0.0, stride=1, sweepAngle=0.0, orientationSensor="", device="cpu", useTracking=False, command="reconstruct",
                 report="", outputVolume=None, outputSegmentation=None, outputTrajectory=None)
        p.update(fields)
        return types.SimpleNamespace(**p)

    def test_frames_from_node_take_the_whole_transform_chain(self):
        browser, _, _ = self._recording()
        frames, geometry, ijk, seq = self.logic.framesFromNode(browser, True)
        self.assertEqual(frames.shape, (T, H, W))
        np.testing.assert_allclose(geometry.spacing, SP, rtol=1e-9)
        self.assertEqual(browser.GetSelectedItemNumber(), 3)
        for t in range(T):  # dc2's place of pixel (row i, col j) == where Slicer shows it, LPS
            for i, j in ((0, 0), (H - 1, W - 1), (ROW, COL)):
                np.testing.assert_allclose(geometry.poses_lps[t] @ [j * SP[0], i * SP[1], 0, 1],
                                           F @ REF @ PROBE[t] @ CAL @ ijk[t] @ [j, i, 0, 1], atol=1e-9)
        _, untracked, _, _ = self.logic.framesFromNode(browser, False)
        self.assertIsNone(untracked.poses_lps)
        np.testing.assert_allclose(untracked.spacing, SP, rtol=1e-9)

    def test_a_placeholder_scene_is_refused_and_the_fields_are_honoured(self):
        browser, _, _ = self._recording(calibrated=False)
        with self.assertRaisesRegex(SweepError, "placeholder.*Calibration.*Pixel spacing"):
            self.logic.start(self._params(inputNode=browser, useTracking=True))
        self.assertEqual(list(self.tmp.iterdir()), [])  # nothing exported, no temporary folder left
        _, g, _, _ = self.logic.framesFromNode(browser, True, pixelSpacing=(0.3, 0.3))
        self.assertEqual(g.spacing, (0.3, 0.3))
        cal_file = self.tmp / "ImageToProbe.txt"
        np.savetxt(cal_file, CAL)
        _, g, ijk, _ = self.logic.framesFromNode(browser, True, calibration=cal_file)
        np.testing.assert_allclose(g.spacing, SP, rtol=1e-9)
        np.testing.assert_allclose(g.poses_lps[5] @ [COL * SP[0], ROW * SP[1], 0, 1],
                                   F @ REF @ PROBE[5] @ CAL @ [COL, ROW, 0, 1], atol=1e-9)

    def test_start_exports_what_dc2_reads_back(self):
        from dc2core.io import read_sweep, require_metric_spacing

        browser, mask_browser, _ = self._recording()
        self.logic.pythonExecutable = lambda: shutil.which("true")  # a child that does nothing: the export stays
        for tracking in (True, False):
            job = self.logic.start(self._params(inputNode=browser, maskNode=mask_browser, useTracking=tracking))
            try:
                job.process.wait(timeout=60)
                flags = job.process.command[job.process.command.index("--progress-format") + 2:]
                sweep = read_sweep(job.workdir / "Image_Reference.igs.mha",
                                   spacing=(0.3, 0.25) if "--pixel-spacing" in flags else None)
                require_metric_spacing(sweep)  # what dc2 reconstruct refused of the 1 mm export before
                self.assertEqual(sweep.masks.shape, (T, H, W))
                np.testing.assert_allclose(sweep.spacing, SP, rtol=1e-6)
                if tracking:  # the tracked export says it all; dc2 is told nothing more
                    self.assertFalse({"--pixel-spacing", "--calibration"} & set(flags), flags)
                    np.testing.assert_allclose(sweep.pixel_to_world() @ [COL, ROW, 0, 1],
                                               [F @ REF @ p @ CAL @ [COL, ROW, 0, 1] for p in PROBE], atol=1e-5)
                else:  # untracked: the spacing is given to dc2 as --pixel-spacing, so it takes it as it is
                    self.assertIsNone(sweep.poses)
                    self.assertEqual(flags[0], "--pixel-spacing")
                    np.testing.assert_allclose([float(v) for v in flags[1:3]], SP, rtol=1e-9)
            finally:
                self.logic.discard(job)

    @unittest.skipUnless(os.environ.get("DC2_PYTHON"), "DC2_PYTHON names no Python with dc2core to run dc2")
    def test_compound_end_to_end_puts_the_disc_where_slicer_showed_it(self):
        browser, mask_browser, images = self._recording()
        p = self._params(inputNode=browser, maskNode=mask_browser, useTracking=True, command="compound")
        self.logic.run(p, on_event=None, timeout=600)
        expected = np.mean([REF @ PROBE[t] @ CAL @ [COL, ROW, 0, 1] for t in range(T)], axis=0)[:3]
        lab = slicer.vtkMRMLLabelMapVolumeNode()
        self.scene.AddNode(lab)
        ids = vtk.vtkStringArray()
        ids.InsertNextValue(p.outputSegmentation.GetSegmentation().GetNthSegmentID(0))
        self.assertTrue(slicer.vtkSlicerSegmentationsModuleLogic.ExportSegmentsToLabelmapNode(
            p.outputSegmentation, ids, lab, p.outputVolume))
        voxels = np.argwhere(slicer.util.arrayFromVolume(lab) > 0)[:, ::-1]  # (k, j, i) -> (i, j, k)
        centre = (nodes.volume_ijk_to_ras(lab) @ np.r_[voxels.mean(axis=0), 1.0])[:3]
        np.testing.assert_allclose(centre, expected, atol=0.5)  # mm; voxels are about 0.27 mm

    def test_an_orientation_sensor_recorded_by_the_browser_gives_the_sweep_angle(self):
        """An IMU's transform (OrientationSensorToTracker, as PLUS streams it) recorded in the images'
        browser: the module reads its angle from the first to the last frame, whatever the mount, and
        gives dc2 --sweep-angle; an input file's sensor is left to dc2 (--orientation-sensor)."""
        browser, _, _ = self._recording()
        sensor = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "OrientationSensorToTracker-Sequence")
        earth, mount = _rigid(20, -35, 50, [0, 0, 0]), _rigid(-10, 65, 5, [0, 0, 0])
        for t in range(T):
            x = slicer.vtkMRMLLinearTransformNode()
            x.SetMatrixTransformToParent(nodes.numpy_to_matrix(earth @ PROBE[t] @ mount.T))
            sensor.SetDataNodeAtValue(x, f"{0.05 * t:g}")
        browser.AddSynchronizedSequenceNodeID(sensor.GetID())
        self.sequences.UpdateProxyNodesFromSequences(browser)
        rel = PROBE[0][:3, :3].T @ PROBE[T - 1][:3, :3]
        truth = float(np.degrees(np.arccos((np.trace(rel) - 1) / 2)))
        self.assertAlmostEqual(nodes.sensor_sweep_angle(browser, "OrientationSensorToTracker", self.sequences), truth,
                               places=6)
        self.assertEqual(browser.GetSelectedItemNumber(), 3)  # the user's selection is kept
        self.logic.pythonExecutable = lambda: shutil.which("true")
        job = self.logic.start(self._params(inputNode=browser, useTracking=True,
                                            orientationSensor="OrientationSensorToTracker"))
        try:
            job.process.wait(timeout=60)
            cmd = job.process.command
            self.assertAlmostEqual(float(cmd[cmd.index("--sweep-angle") + 1]), truth, places=6)
            self.assertNotIn("--orientation-sensor", cmd)
        finally:
            self.logic.discard(job)
        self.assertEqual(nodes.given_angle(0.0, "OrientationSensorToTracker", None, self.sequences),
                         (None, "OrientationSensorToTracker"))  # a file: dc2 reads the sensor
        with self.assertRaisesRegex(ValueError, "records no such transform .*ProbeToReference"):
            self.logic.start(self._params(inputNode=browser, orientationSensor="GyroToTracker"))
        with self.assertRaisesRegex(ValueError, "not both"):
            self.logic.start(self._params(inputNode=browser, orientationSensor="OrientationSensorToTracker",
                                          sweepAngle=20.0))
        self.assertEqual(sorted(p.name for p in self.tmp.iterdir()), [])  # the refused runs left nothing

    def test_the_replay_moves_1_mm_frames_where_the_trajectory_puts_them(self):
        """What finish() does with dc2's trajectory (here: the tracked poses themselves, as dc2 compound
        keeps them), on frames whose pixel scale only the ImageToProbe carries (a 3 % shear in it too)."""
        shear = np.eye(4)
        shear[0, 1] = 0.03
        cal = CAL @ np.diag([1 / SP[0], 1 / SP[1], 1.0, 1.0]) @ shear @ np.diag([SP[0], SP[1], 1.0, 1.0])
        browser, _, images = self._recording(cal=cal)
        _, g, ijk, seq = self.logic.framesFromNode(browser, True)
        self.assertIsNotNone(g.image_affine)
        moves = results.replay_transforms(results.poses_lps_to_ras(g.poses_lps), g.spacing, ijk[0], g.image_affine)
        replay = nodes.add_replay_browser(self.scene, self.sequences, nodes.add_transform_sequence(self.scene, moves),
                                          seq, name="replay")
        proxy = replay.GetProxyNode(images)
        for t in (0, 4, T - 1):
            replay.SetSelectedItemNumber(t)
            self.sequences.UpdateProxyNodesFromSequences(replay)
            m = vtk.vtkMatrix4x4()
            proxy.GetParentTransformNode().GetMatrixTransformToWorld(m)
            for i, j in ((0, 0), (H - 1, W - 1)):
                np.testing.assert_allclose(nodes.matrix_to_numpy(m) @ nodes.volume_ijk_to_ras(proxy) @ [j, i, 0, 1],
                                           REF @ PROBE[t] @ cal @ [j, i, 0, 1], atol=1e-9)


if __name__ == "__main__":
    unittest.main()
