"""Write a SlicerIGT recording as Slicer saves it (a MRML bundle), with Slicer's own classes, and
where Slicer's sequence browser puts chosen pixels of every frame in the scene's world.

Run under a Python with Kitware's slicer-core wheel (``DC2_SLICER_PY``) by ``test_slicer_scene_files.py``::

    python make_slicer_scene.py OUT.mrb OUT.json [--two-images] [--odd-names] [--generic-top] [--top-not-played]
                                                 [--depth-change]

The scene: an image sequence (20 Hz, 0.3 x 0.25 mm pixels) whose proxy volume sits under a fixed
ImageToProbe calibration (a rotation and an offset) under the recorded ProbeToReference (40 Hz: a
tilt and a slide) under a fixed ReferenceToRas, as a SlicerIGT user's scene has it. OUT.json holds
for each image item the RAS positions of pixels (0, 0), (W-1, 0) and (0, H-1), read from the
proxy nodes after the browser selected that item: the scene's own answer.

Variants a user's scene can be: ``--odd-names`` (node names, hence file names, with spaces, ``%`` and
non-ASCII letters: Slicer URL-encodes them in the MRML), ``--generic-top`` (ReferenceToRas a generic
``vtkMRMLTransformNode`` holding a matrix, as a registration such as Elastix creates), ``--top-not-played``
(ReferenceToRas recorded too, but its sequence's playback unchecked in the browser: Slicer leaves the proxy
as saved), ``--depth-change`` (the pixel spacing changes during the recording: Slicer saves the image
sequence item by item as a ``.seq.mrb``), ``--embedded-pose`` (no transform sequence: each image item
carries its pose in its own IJKToRAS, as OpenIGTLinkIF sets it from an IMAGE message whose matrix
PLUS filled with ImageToReference, ``EmbeddedTransformToFrame``; the image is directly under the
fixed ReferenceToRas, and Slicer saves the sequence as a ``.seq.mrb``).
"""
import json
import sys
from pathlib import Path

import numpy as np
import slicer
import vtk
from vtk.util import numpy_support

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "SlicerDC2"))
from SlicerDC2Lib.nodes import matrix_to_numpy, numpy_to_matrix as matrix  # noqa: E402  the module's own

T, H, W = 6, 40, 30
out_mrb, out_json = sys.argv[1], sys.argv[2]
two = "--two-images" in sys.argv
odd = "--odd-names" in sys.argv
generic_top = "--generic-top" in sys.argv
top_not_played = "--top-not-played" in sys.argv
depth_change = "--depth-change" in sys.argv
embedded = "--embedded-pose" in sys.argv

scene = slicer.vtkMRMLScene()
logic = slicer.vtkSlicerSequencesLogic()
logic.SetMRMLScene(scene)


def rot_x(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


cal = np.array([[0, -1, 0, 12.0], [1, 0, 0, -4.0], [0, 0, 1, 2.5], [0, 0, 0, 1]])  # ImageToProbe
top = rot_x(90.0)
top[:3, 3] = [1.0, 2.0, 3.0]  # ReferenceToRas: the tracker's frame in the scene

if generic_top:
    ref = scene.AddNewNodeByClass("vtkMRMLTransformNode", "ReferenceToRas")
    linear = vtk.vtkTransform()
    linear.SetMatrix(matrix(top))
    ref.SetAndObserveTransformToParent(linear)
else:
    ref = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "ReferenceToRas")
    ref.SetMatrixTransformToParent(matrix(top))
probe = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "Probe 50% ToReference" if odd else "ProbeToReference")
probe.SetAndObserveTransformNodeID(ref.GetID())
calnode = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "Image To Probe é" if odd else "ImageToProbe")
calnode.SetMatrixTransformToParent(matrix(cal))
calnode.SetAndObserveTransformNodeID(probe.GetID())
img = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Bild Sonde ü" if odd else "Image_Reference")
img.SetSpacing(0.3, 0.25, 1.0)
img.SetAndObserveTransformNodeID((ref if embedded else calnode).GetID())

imgseq = scene.AddNewNodeByClass("vtkMRMLSequenceNode", img.GetName() + "-Sequence")
trseq = scene.AddNewNodeByClass("vtkMRMLSequenceNode", probe.GetName() + "-Sequence")
rng = np.random.default_rng(7)
for k in range(T):
    pix = rng.integers(0, 255, (1, H, W), dtype=np.uint8)
    data = vtk.vtkImageData()
    data.SetDimensions(W, H, 1)
    data.AllocateScalars(vtk.VTK_UNSIGNED_CHAR, 1)
    data.GetPointData().GetScalars().DeepCopy(numpy_support.numpy_to_vtk(pix.ravel()))
    img.SetAndObserveImageData(data)
    if depth_change and k == T // 2:
        img.SetSpacing(0.4, 0.35, 1.0)
    if embedded:  # ImageToReference (pixels -> mm) at this frame's time, as the IMAGE message carries it
        m = rot_x(3.0 * k)
        m[:3, 3] = [5.0 + 0.6 * k, -3.0 + 0.2 * k, 40.0 + 1.4 * k]
        img.SetIJKToRASMatrix(matrix(m @ cal @ np.diag([0.3, 0.25, 1.0, 1.0])))
    imgseq.SetDataNodeAtValue(img, f"{0.05 * k:.3f}")
for k in range(2 * T):  # 40 Hz: every image time has a transform of its own
    m = rot_x(1.5 * k)
    m[:3, 3] = [5.0 + 0.3 * k, -3.0 + 0.1 * k, 40.0 + 0.7 * k]
    probe.SetMatrixTransformToParent(matrix(m))
    trseq.SetDataNodeAtValue(probe, f"{0.025 * k:.3f}")
browser = scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Recording")
browser.SetAndObserveMasterSequenceNodeID(imgseq.GetID())
browser.AddProxyNode(img, imgseq, False)
if not embedded:
    browser.AddSynchronizedSequenceNodeID(trseq.GetID())
    browser.AddProxyNode(probe, trseq, False)
if top_not_played:  # ReferenceToRas recorded too, but not played back: its proxy stays as it was saved
    refseq = scene.AddNewNodeByClass("vtkMRMLSequenceNode", "ReferenceToRas-Sequence")
    for k in range(T):
        m = rot_x(90.0 + 5 * k)
        m[:3, 3] = [1.0 + k, 2.0, 3.0 - k]
        ref.SetMatrixTransformToParent(matrix(m))
        refseq.SetDataNodeAtValue(ref, f"{0.05 * k:.3f}")
    ref.SetMatrixTransformToParent(matrix(top))
    browser.AddSynchronizedSequenceNodeID(refseq.GetID())
    browser.AddProxyNode(ref, refseq, False)
    browser.SetPlayback(refseq, False)
if two:  # a second image sequence (another recording of the session), not under any transform
    other = scene.AddNewNodeByClass("vtkMRMLSequenceNode", "Webcam-Sequence")
    cam = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Webcam")
    for k in range(3):
        data = vtk.vtkImageData()
        data.SetDimensions(8, 6, 1)
        data.AllocateScalars(vtk.VTK_UNSIGNED_CHAR, 1)
        data.GetPointData().GetScalars().Fill(k)
        cam.SetAndObserveImageData(data)
        other.SetDataNodeAtValue(cam, f"{k:.3f}")
    b2 = scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Camera")
    b2.SetAndObserveMasterSequenceNodeID(other.GetID())
    b2.AddProxyNode(cam, other, False)

answer = []
for k in range(T):
    browser.SetSelectedItemNumber(k)
    logic.UpdateProxyNodesFromSequences(browser)
    proxy = browser.GetProxyNode(imgseq)
    ijk = vtk.vtkMatrix4x4()
    proxy.GetIJKToRASMatrix(ijk)
    world = vtk.vtkMatrix4x4()
    proxy.GetParentTransformNode().GetMatrixTransformToWorld(world)
    a = matrix_to_numpy(world) @ matrix_to_numpy(ijk)
    answer.append({"index": float(imgseq.GetNthIndexValue(k)),
                   "ras": [(a @ [i, j, 0, 1])[:3].tolist() for i, j in ((0, 0), (W - 1, 0), (0, H - 1))]})
assert scene.WriteToMRB(out_mrb), "WriteToMRB failed"
with open(out_json, "w") as fh:
    json.dump({"frames": answer, "shape": [T, H, W]}, fh)
