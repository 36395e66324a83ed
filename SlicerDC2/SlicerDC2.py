"""SlicerDC2: sensorless freehand 3D ultrasound reconstruction in 3D Slicer.

The widget only gathers inputs (a typed parameter node) and calls the logic.
The logic exports the frames to a temporary file and runs
``python -m dc2core reconstruct`` in a separate process, so torch never loads
into Slicer's GUI process; it then loads the volume, the prostate segmentation
and the trajectory into the scene (Live: ``dc2 live`` on an OpenIGTLinkIF connector,
then the same). Everything that is not a Slicer call lives in ``SlicerDC2Lib``
(tested outside Slicer, see ``tests/slicer/``).

From the Python console, without the GUI::

    logic = slicer.util.getModuleLogic("SlicerDC2")
    p = logic.getParameterNode()
    p.inputNode = slicer.util.getNode("Image_Reference")   # a sequence browser
    result = logic.run(p)                                  # blocks; prints progress
"""
from __future__ import annotations

import dataclasses
import importlib.util
import logging
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Annotated, Callable, Optional, Union

import numpy as np
import qt
import vtk

import slicer
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import Choice, WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (ScriptedLoadableModule, ScriptedLoadableModuleLogic,
                                           ScriptedLoadableModuleTest, ScriptedLoadableModuleWidget)
from slicer.util import VTKObservationMixin
from slicer import (vtkMRMLScalarVolumeNode, vtkMRMLSegmentationNode, vtkMRMLSequenceBrowserNode,
                    vtkMRMLSequenceNode)

from SlicerDC2Lib import export, live, nodes, results, runner


class SlicerDC2(ScriptedLoadableModule):
    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("DC2 Freehand 3D Ultrasound")
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "Ultrasound")]
        self.parent.dependencies = ["Sequences", "Segmentations"]
        self.parent.contributors = ["DC2 developers"]
        self.parent.helpText = _(
            "Reconstructs a 3D volume, a prostate segmentation and the probe trajectory from a freehand "
            "2D ultrasound sweep without a tracker (DC2-Net). The computation runs in a separate Python "
            "process (python -m dc2core reconstruct). See docs/slicer.md in the DC2 repository.")
        self.parent.acknowledgementText = _("Built on the DC2 project (dc2core).")


@parameterNodeWrapper
class SlicerDC2ParameterNode:
    """What the user chose. An ``inputFile`` (video, .igs.mha, .seq.nrrd, .mrb, .dcm, TUS-REC .h5) wins over ``inputNode``."""

    inputNode: Union[vtkMRMLSequenceBrowserNode, vtkMRMLScalarVolumeNode]
    inputFile: Path
    maskNode: Union[vtkMRMLSequenceBrowserNode, vtkMRMLScalarVolumeNode]
    modelFile: Path  # empty = the default estimator (bundled DC2-Net + registration in-plane)
    calibrationFile: Path  # empty = none; a PLUS device set, .tfm/.h5 or 4x4 text (dc2 --calibration)
    pixelSpacing: Annotated[float, WithinRange(0.0, 5.0)] = 0.0  # mm, for a video / PNG input file; 0 = from the file
    voxelSize: Annotated[float, WithinRange(0.0, 10.0)] = 0.0  # output voxel mm; 0 = dc2's default
    stride: Annotated[int, WithinRange(1, 64)] = 1
    sweepAngle: Annotated[float, WithinRange(0.0, 179.9)] = 0.0  # the sweep's known whole rotation, deg; 0 = not known
    orientationSensor: str = ""  # an IMU's transform the input recorded (OrientationSensorToTracker); "" = none
    device: Annotated[str, Choice(list(runner.DEVICES))] = "auto"
    useTracking: bool = False  # pass the sequence's tracking transforms to dc2 (evaluation / anchoring)
    command: str = "reconstruct"
    liveImageDevice: str = live.IMAGE_DEVICE  # dc2 live --image-device: the image node the connector sends
    liveTransformDevice: str = live.TRANSFORM_DEVICE  # the transform node the live poses arrive in
    liveFrames: Annotated[int, WithinRange(0, 1000000)] = 0  # stop after this many frames; 0 = at Stop
    liveOutputFolder: Path  # empty = a temporary folder, deleted once loaded; else a new live-* folder in it
    outputVolume: vtkMRMLScalarVolumeNode
    outputSegmentation: vtkMRMLSegmentationNode
    outputTrajectory: vtkMRMLSequenceNode
    report: str = ""


_given = runner.given_path  # a path field that holds a path


@dataclasses.dataclass
class SlicerDC2Job:
    """A started run: the child process and what is needed to load its outputs."""

    process: runner.DC2Process
    workdir: Path
    out_dir: Path
    name: str
    frames_sequence: vtkMRMLSequenceNode
    frame_ijk_to_ras: Optional[np.ndarray]
    spacing: Optional[tuple]
    liveRun: Optional[live.LiveRun] = None  # a Live run: where dc2 live connected, its options
    image_affine: Optional[np.ndarray] = None  # the frames' non-rigid residual (export.FrameGeometry)
    notes: tuple = ()  # what the export found (shown before the report)


class SlicerDC2Widget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._job = None
        self._timer = qt.QTimer()
        self._timer.setInterval(200)
        self._timer.timeout.connect(self.onPoll)

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/SlicerDC2.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)
        self.logic = SlicerDC2Logic()
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
        self.ui.applyButton.connect("clicked(bool)", self.onApply)
        self.ui.cancelButton.connect("clicked(bool)", self.onCancel)
        self.ui.liveStartButton.connect("clicked(bool)", self.onLiveStart)
        self.ui.liveStopButton.connect("clicked(bool)", self.onLiveStop)
        self.ui.liveConnectorSelector.connect("currentNodeChanged(vtkMRMLNode*)", self._updateButtons)
        self.ui.progressBar.hide()
        self.initializeParameterNode()

    def cleanup(self) -> None:
        self.onCancel()
        self.removeObservers()

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None

    def onSceneStartClose(self, caller, event) -> None:
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())

    def setParameterNode(self, parameterNode) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
        self._parameterNode = parameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
            self.ui.reportText.setPlainText(self._parameterNode.report)
        self._updateButtons()

    def _updateButtons(self, caller=None, event=None) -> None:
        running = self._job is not None
        p = self._parameterNode
        ready = p is not None and (p.inputNode is not None or _given(p.inputFile))
        self.ui.applyButton.enabled = ready and not running
        self.ui.cancelButton.enabled = running
        self.ui.liveStartButton.enabled = (p is not None and not running
                                           and self.ui.liveConnectorSelector.currentNode() is not None)
        self.ui.liveStopButton.enabled = running and bool(self._job.liveRun) and not self._job.process.stop_requested

    def onApply(self) -> None:
        p = self._parameterNode
        with slicer.util.tryWithErrorDisplay(_("Could not start DC2."), waitCursor=True):
            if not self.logic.ensureDependencies(ask=True):
                return
            self._job = self.logic.start(p)
            self.ui.progressBar.show()
            self.ui.progressBar.setValue(0)
            self.ui.statusLabel.text = _("Starting dc2 ...")
            self._timer.start()
        self._updateButtons()

    def onLiveStart(self) -> None:
        with slicer.util.tryWithErrorDisplay(_("Could not start dc2 live."), waitCursor=True):
            if not self.logic.ensureDependencies(ask=True):
                return
            self._job = self.logic.startLive(self._parameterNode, self.ui.liveConnectorSelector.currentNode())
            self.ui.progressBar.hide()
            self.ui.statusLabel.text = _("Starting dc2 live ...")
            self.ui.reportText.setPlainText(self._job.liveRun.note())
            self._timer.start()
        self._updateButtons()

    def onLiveStop(self) -> None:
        """Ask dc2 live to stop (SIGINT): it answers what arrived, reconstructs, writes; onPoll then loads it."""
        with slicer.util.tryWithErrorDisplay(_("Could not stop dc2 live.")):
            if self._job is not None and self._job.process.request_stop():
                self.ui.statusLabel.text = _("Stopping: dc2 live reconstructs what arrived ...")
        self._updateButtons()

    def onCancel(self) -> None:
        if self._job is not None:
            self._timer.stop()
            self._job.process.cancel()
            self.logic.discard(self._job)
            self._job = None
            self.ui.statusLabel.text = _("Cancelled.")
            self.ui.progressBar.hide()
        self._updateButtons()

    def onPoll(self) -> None:
        job = self._job
        for event in job.process.events():
            if event.kind == "progress":
                self.ui.statusLabel.text, percent = live.status_text(event)
                self.ui.progressBar.setVisible(percent is not None)
                self.ui.progressBar.setValue(percent or 0)
            elif event.kind == "stage":
                self.ui.progressBar.setValue(0)
                self.ui.statusLabel.text = event.stage
            elif event.kind == "message":
                logging.info("dc2: %s", event.text)
                self.ui.reportText.appendPlainText(event.text)
        note = job.liveRun.attach(slicer.mrmlScene) if job.liveRun is not None else None
        if note:
            self.ui.reportText.appendPlainText(note)
        if job.process.running():
            return
        self._timer.stop()
        self._job = None
        self.ui.progressBar.hide()
        with slicer.util.tryWithErrorDisplay(_("DC2 failed."), waitCursor=True):
            try:
                self.logic.finish(job, self._parameterNode)
                self.ui.statusLabel.text = _("Done.")
                self.ui.reportText.setPlainText(self._parameterNode.report)
                slicer.util.setSliceViewerLayers(background=self._parameterNode.outputVolume, fit=True)
            finally:
                self.logic.discard(job)
        self._updateButtons()


class SlicerDC2Logic(ScriptedLoadableModuleLogic):
    """Works without the widget: ``start`` + ``finish`` (GUI), or ``run`` (blocking)."""

    def getParameterNode(self):
        return SlicerDC2ParameterNode(super().getParameterNode())

    # -- dependencies ------------------------------------------------------
    def pythonExecutable(self) -> str:
        """The Python that runs dc2: ``DC2_PYTHON`` if set, else Slicer's own ``PythonSlicer``."""
        exe = os.environ.get("DC2_PYTHON") or shutil.which("PythonSlicer")
        if not exe:
            raise RuntimeError("PythonSlicer was not found next to Slicer; set DC2_PYTHON to a Python with dc2core")
        return exe

    def ensureDependencies(self, ask: bool = True) -> bool:
        """Install dc2core (which brings torch) into Slicer's Python on first use, after asking."""
        if os.environ.get("DC2_PYTHON"):
            return True  # the user's own Python: theirs to equip
        if importlib.util.find_spec("dc2core") is not None and importlib.util.find_spec("torch") is not None:
            return True
        source = Path(__file__).resolve().parent.parent  # a source checkout holds pyproject.toml here
        target = str(source) if (source / "pyproject.toml").is_file() and (source / "dc2core").is_dir() else "dc2core"
        if ask and not slicer.util.confirmOkCancelDisplay(
                _("DC2 needs the Python packages dc2core and torch (about 1 GB), not installed yet in "
                  "Slicer's Python. Install them now from {target}?").format(target=target),
                windowTitle=_("DC2: install dependencies")):
            return False
        if importlib.util.find_spec("torch") is None and importlib.util.find_spec("PyTorchUtils") is not None:
            slicer.modules.pytorchutils.logic().installTorch(askConfirmation=False)  # the right CUDA build
        with slicer.util.WaitCursor():
            slicer.util.pip_install([target])  # a list: a path with spaces stays one argument
        importlib.invalidate_caches()
        return importlib.util.find_spec("dc2core") is not None

    # -- running -----------------------------------------------------------
    def start(self, p) -> SlicerDC2Job:
        """Export the input, start ``dc2`` (non-blocking) and return the job."""
        frames_sequence = frame_ijk_to_ras = spacing = geometry = None
        pixel_spacing = (p.pixelSpacing, p.pixelSpacing) if p.pixelSpacing else None
        calibration = Path(p.calibrationFile) if _given(p.calibrationFile) else None
        if _given(p.inputFile):
            input_path, name = Path(p.inputFile), Path(p.inputFile).name.split(".")[0]
        elif p.inputNode is not None:  # the fields go into the frames' geometry; dc2 gets what the export says
            name = p.inputNode.GetName()
            frames, geometry, frame_ijk, frames_sequence = self.framesFromNode(p.inputNode, p.useTracking,
                                                                               pixel_spacing, calibration)
            frame_ijk_to_ras, spacing = frame_ijk[0], geometry.spacing
            masks = None if p.maskNode is None else nodes.input_frames(p.maskNode)[0]
        else:
            raise ValueError(_("Choose an input: a sequence browser, a volume, or a file."))
        recon = p.command == "reconstruct"  # dc2 compound (the tests') takes no stride, no sweep angle
        angle, sensor = nodes.given_angle(p.sweepAngle, p.orientationSensor, None if _given(p.inputFile) else p.inputNode,
                                          slicer.modules.sequences.logic()) if recon else (None, None)
        workdir = Path(tempfile.mkdtemp(prefix="SlicerDC2-", dir=slicer.app.temporaryPath))
        if geometry is not None:
            exported = export.write_sweep_file(workdir, frames, spacing, poses_lps=geometry.poses_lps, masks=masks,
                                               name=re.sub(r"[^A-Za-z0-9_-]+", "_", name) or "sweep",
                                               image_affine=geometry.image_affine)
            input_path, pixel_spacing, calibration = exported.path, exported.pixel_spacing, exported.calibration
        options = runner.DC2Options(command=p.command, model=Path(p.modelFile) if _given(p.modelFile) else None,
                                    calibration=calibration, pixel_spacing=pixel_spacing,
                                    voxel_size=p.voxelSize or None, stride=p.stride if recon else None,
                                    device=p.device, sweep_angle=angle, orientation_sensor=sensor)
        out_dir = workdir / "result"
        cmd = runner.build_command(input_path, out_dir, options, python=self.pythonExecutable())
        logging.info("SlicerDC2: running %s", subprocess.list2cmdline(cmd))
        return SlicerDC2Job(process=runner.DC2Process(cmd, out_dir=out_dir), workdir=workdir, out_dir=out_dir,
                            name=name, frames_sequence=frames_sequence, frame_ijk_to_ras=frame_ijk_to_ras,
                            spacing=spacing, image_affine=geometry and geometry.image_affine,
                            notes=geometry.notes if geometry else ())

    def startLive(self, p, connector) -> SlicerDC2Job:
        """Start ``dc2 live`` against ``connector`` (a vtkMRMLIGTLConnectorNode), non-blocking; stop it
        with ``job.process.request_stop()``, then ``finish`` loads what it wrote (docs/slicer.md, Live)."""
        options = live.LiveOptions(
            image_device=p.liveImageDevice.strip(), transform_device=p.liveTransformDevice.strip(),
            frames=p.liveFrames or None, model=Path(p.modelFile) if _given(p.modelFile) else None,
            calibration=Path(p.calibrationFile) if _given(p.calibrationFile) else None, device=p.device,
            pixel_spacing=(p.pixelSpacing, p.pixelSpacing) if p.pixelSpacing else None, voxel_size=p.voxelSize or None,
            sweep_angle=p.sweepAngle or None, orientation_sensor=p.orientationSensor.strip() or None)
        workdir = Path(tempfile.mkdtemp(prefix="SlicerDC2-live-", dir=slicer.app.temporaryPath))
        try:
            out_dir = live.output_folder(p.liveOutputFolder) if _given(p.liveOutputFolder) else workdir / "result"
            run = live.start_live(connector, out_dir, options, python=self.pythonExecutable())
        except Exception:
            shutil.rmtree(workdir, ignore_errors=True)
            raise
        return SlicerDC2Job(process=run.process, workdir=workdir, out_dir=out_dir, name=f"{options.image_device} live",
                            frames_sequence=None, frame_ijk_to_ras=None, spacing=None, liveRun=run)

    def framesFromNode(self, node, useTracking: bool = False, pixelSpacing=None, calibration=None):
        """A browser or a volume -> (frames, export.FrameGeometry, (T,4,4) frame IJKToRAS, sequence or None).

        The pixel scale and the poses come from the image's whole transform to world (every transform
        above it, recorded ones at each frame's item: nodes.image_chain), with the Pixel spacing and
        Calibration fields where the scene does not scale the pixels (export.frame_geometry)."""
        arrays, ijk, seq, chain = nodes.input_frames(node, slicer.modules.sequences.logic())
        frames = export.frames_from_arrays(arrays)
        geometry = export.frame_geometry(ijk, chain.to_world, height=frames.shape[1], name=node.GetName(),
                                         transforms=chain.transforms, use_tracking=useTracking,
                                         pixel_spacing=pixelSpacing, calibration=calibration)
        geometry = dataclasses.replace(geometry, notes=chain.notes + geometry.notes)
        for note in geometry.notes:
            logging.warning("SlicerDC2: %s", note)
        return frames, geometry, ijk, seq

    def finish(self, job: SlicerDC2Job, p) -> results.DC2Outputs:
        """Load a finished job's outputs into the scene and record them in ``p``."""
        result = job.process.result()
        if not result.ok:
            raise RuntimeError(result.error_text())
        out = results.collect_outputs(job.out_dir)
        scene = slicer.mrmlScene
        p.outputVolume = nodes.add_volume(scene, out.volume, name=f"{job.name} DC2 volume")
        if out.segmentation is not None:
            p.outputSegmentation = nodes.add_segmentation(scene, out.segmentation, p.outputVolume,
                                                          name=f"{job.name} DC2 segmentation")
        if out.trajectory is not None:
            poses_ras = results.poses_lps_to_ras(results.read_trajectory_csv(out.trajectory))
            p.outputTrajectory = nodes.add_transform_sequence(scene, poses_ras, name=f"{job.name} DC2 trajectory")
            replay = p.outputTrajectory
            if job.frames_sequence is not None:
                moves = results.replay_transforms(poses_ras, job.spacing, job.frame_ijk_to_ras, job.image_affine)
                replay = nodes.add_transform_sequence(scene, moves, name=f"{job.name} DC2 frame placement")
            nodes.add_replay_browser(scene, slicer.modules.sequences.logic(), replay, job.frames_sequence,
                                     name=f"{job.name} DC2 replay")
        text = results.report_text(out.report)
        p.report = "\n".join([*job.notes, *result.messages, text])
        return out

    def discard(self, job: SlicerDC2Job) -> None:
        shutil.rmtree(job.workdir, ignore_errors=True)

    def run(self, p, on_event: Optional[Callable] = print, timeout: Optional[float] = None,
            keep_files: bool = False) -> results.DC2Outputs:
        """Blocking run for the Python console and tests; ``keep_files`` keeps dc2's output folder."""
        job = self.start(p)
        try:
            job.process.wait(on_event=on_event, timeout=timeout)
            return self.finish(job, p)
        finally:
            if not keep_files:
                self.discard(job)


class SlicerDC2Test(ScriptedLoadableModuleTest):
    """End to end inside Slicer: simulate a sweep with dc2, load it as a sequence, reconstruct."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_reconstruct_simulated_sweep()

    def test_reconstruct_simulated_sweep(self):
        logic = SlicerDC2Logic()
        self.assertTrue(logic.ensureDependencies(ask=False))
        from dc2core.io import read_sweep  # numpy-level reader; no torch in Slicer's process

        tmp = Path(tempfile.mkdtemp(prefix="SlicerDC2Test-", dir=slicer.app.temporaryPath))
        sweep_file = tmp / "sim.igs.mha"
        subprocess.run([logic.pythonExecutable(), "-m", "dc2core", "simulate", "--out", str(sweep_file),
                        "--frames", "40", "--height", "160", "--width", "200", "--seed", "3"], check=True)
        sweep = read_sweep(sweep_file)  # frames, spacing, masks (sim_mask.igs.mha)
        browsers = []
        for name, stack in (("sim frames", sweep.frames), ("sim masks", sweep.masks)):
            seq = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSequenceNode", name)
            for t, frame in enumerate(stack):
                v = slicer.vtkMRMLLabelMapVolumeNode() if name == "sim masks" else slicer.vtkMRMLScalarVolumeNode()
                slicer.util.updateVolumeFromArray(v, frame[None])
                v.SetSpacing(sweep.spacing[0], sweep.spacing[1], 1.0)
                seq.SetDataNodeAtValue(v, str(t))
            browser = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", name)
            nodes._set_primary(browser, seq)
            slicer.modules.sequences.logic().UpdateProxyNodesFromSequences(browser)
            browsers.append(browser)
        frames = sweep.frames

        p = logic.getParameterNode()
        p.inputNode, p.maskNode = browsers
        p.device = "cpu"
        out = logic.run(p, on_event=None, timeout=1800, keep_files=True)

        self.assertIsNotNone(p.outputVolume)
        expected = results.ijk_to_ras(results.read_geometry(out.volume))
        np.testing.assert_allclose(nodes.volume_ijk_to_ras(p.outputVolume), expected, atol=1e-4)
        self.assertIsNotNone(p.outputTrajectory)
        self.assertEqual(p.outputTrajectory.GetNumberOfDataNodes(), len(frames))
        self.assertIsNotNone(p.outputSegmentation)  # the given masks, posed on the volume's grid
        segmentation = p.outputSegmentation.GetSegmentation()
        self.assertTrue(segmentation.GetSegmentIdBySegmentName(nodes.SEGMENT_NAME))
        self.assertTrue(p.report)
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(out.out_dir.parent, ignore_errors=True)
        self.delayDisplay("SlicerDC2 end-to-end test passed")
