"""MRML-level helpers: read frames out of Slicer nodes, build the result nodes.

These use only Slicer's MRML classes and ``slicer.util`` array helpers (no
``slicer.app``, no Qt), so they run both inside Slicer and under Kitware's
``slicer-core`` wheel, where ``tests/slicer/test_slicer_mrml.py`` checks them
against real ``vtkMRMLScalarVolumeNode`` / ``vtkMRMLSequenceNode`` objects.
"""
from __future__ import annotations

import numpy as np

#: The segment DC2 produces, with its DICOM / SNOMED-CT terminology.
SEGMENT_NAME = "prostate"
SEGMENT_COLOR = (0.85, 0.55, 0.35)
CATEGORY = ("SCT", "91723000", "Anatomical Structure")
TYPE = ("SCT", "41216001", "Prostate")
TERMINOLOGY_CONTEXT = "Segmentation category and type - DICOM master list"
ANATOMIC_CONTEXT = "Anatomic codes - DICOM master list"


def terminology_entry() -> str:
    """The serialized terminology tag Slicer stores on a segment (``TerminologyEntry``).

    Format: ``context~category~type~typeModifier~anatomicContext~region~regionModifier``,
    each code ``scheme^value^meaning``.
    """
    code = "^".join
    return "~".join([TERMINOLOGY_CONTEXT, code(CATEGORY), code(TYPE), "^^", ANATOMIC_CONTEXT, "^^", "^^"])


def matrix_to_numpy(vtk_matrix) -> np.ndarray:
    return np.array([[vtk_matrix.GetElement(r, c) for c in range(4)] for r in range(4)])


def numpy_to_matrix(array):
    import vtk

    m = vtk.vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            m.SetElement(r, c, float(array[r][c]))
    return m


def volume_ijk_to_ras(volume_node) -> np.ndarray:
    """(4, 4) IJKToRAS of a volume node (its own geometry, parent transforms excluded)."""
    import vtk

    m = vtk.vtkMatrix4x4()
    volume_node.GetIJKToRASMatrix(m)
    return matrix_to_numpy(m)


def set_volume_ijk_to_ras(volume_node, ijk_to_ras) -> None:
    """Give a volume node the geometry of a (4, 4) IJKToRAS (spacing, origin, directions)."""
    volume_node.SetIJKToRASMatrix(numpy_to_matrix(ijk_to_ras))


def frames_from_sequence(sequence_node):
    """A volume sequence -> (list of (1, H, W[, C]) arrays, spacing (sx, sy), (T, 4, 4) IJKToRAS).

    The per-frame IJKToRAS is each frame node's own; the caller composes it with
    the frame's tracking transform when the sequence is tracked.
    """
    import slicer.util

    n = sequence_node.GetNumberOfDataNodes()
    if n == 0:
        raise ValueError(f"sequence {sequence_node.GetName()!r} holds no frames")
    arrays, matrices, spacing = [], [], None
    for i in range(n):
        node = sequence_node.GetNthDataNode(i)
        if node is None or not node.IsA("vtkMRMLScalarVolumeNode") and not node.IsA("vtkMRMLVectorVolumeNode"):
            kind = None if node is None else node.GetClassName()
            raise ValueError(f"item {i} of sequence {sequence_node.GetName()!r} is {kind}, not an image volume")
        arrays.append(np.array(slicer.util.arrayFromVolume(node)))
        matrices.append(volume_ijk_to_ras(node))
        sp = tuple(float(s) for s in node.GetSpacing()[:2])
        if spacing is None:
            spacing = sp
        elif not np.allclose(sp, spacing, rtol=1e-6):
            raise ValueError(f"frame {i} has spacing {sp} mm, frame 0 {spacing} mm: one spacing is expected")
    return arrays, spacing, np.stack(matrices)


def transforms_from_sequence(sequence_node) -> np.ndarray:
    """A linear-transform sequence -> (T, 4, 4) TransformToParent matrices (RAS)."""
    import vtk

    out = []
    for i in range(sequence_node.GetNumberOfDataNodes()):
        node = sequence_node.GetNthDataNode(i)
        if node is None or not node.IsA("vtkMRMLLinearTransformNode"):
            raise ValueError(f"item {i} of sequence {sequence_node.GetName()!r} is not a linear transform")
        m = vtk.vtkMatrix4x4()
        node.GetMatrixTransformToParent(m)
        out.append(matrix_to_numpy(m))
    return np.stack(out) if out else np.zeros((0, 4, 4))


def add_transform_sequence(scene, poses_ras, *, name: str = "DC2 trajectory"):
    """(T, 4, 4) RAS ``frame_to_world`` poses -> a vtkMRMLSequenceNode of vtkMRMLLinearTransformNode.

    Index name ``frame``, index values ``0 .. T-1``. Returns the sequence node
    (added to ``scene``); a browser node for replay is made by the caller.
    """
    import slicer

    poses_ras = np.asarray(poses_ras, dtype=float)
    seq = scene.AddNewNodeByClass("vtkMRMLSequenceNode", name)
    seq.SetIndexName("frame")
    seq.SetIndexUnit("")
    seq.SetIndexType(seq.NumericIndex)
    for i, pose in enumerate(poses_ras):
        t = slicer.vtkMRMLLinearTransformNode()
        t.SetMatrixTransformToParent(numpy_to_matrix(pose))
        seq.SetDataNodeAtValue(t, str(i))
    return seq


def add_prostate_segment(segmentation_node, segment_id: str | None = None) -> str:
    """Name the (single) segment ``prostate`` and give it the SNOMED-CT terminology; returns its id."""
    segmentation = segmentation_node.GetSegmentation()
    if segment_id is None:
        if segmentation.GetNumberOfSegments() == 0:
            raise ValueError("the segmentation has no segment: the prostate labelmap was empty")
        segment_id = segmentation.GetNthSegmentID(0)
    segment = segmentation.GetSegment(segment_id)
    segment.SetName(SEGMENT_NAME)
    segment.SetNameAutoGenerated(False)
    segment.SetColor(*SEGMENT_COLOR)
    segment.SetTag(segment.GetTerminologyEntryTagName(), terminology_entry())
    return segment_id


def _read_into(scene, node, path) -> None:
    """Read an image file into ``node`` with Slicer's own reader, then drop the storage
    node so the data counts as new (the file lives in a temporary folder)."""
    import slicer

    storage = slicer.vtkMRMLVolumeArchetypeStorageNode()
    scene.AddNode(storage)
    storage.SetFileName(str(path))
    ok = storage.ReadData(node)
    scene.RemoveNode(storage)
    if not ok:
        raise ValueError(f"{path}: Slicer could not read this image")


def add_volume(scene, path, *, name: str):
    """``volume.nii.gz`` -> a vtkMRMLScalarVolumeNode in RAS (Slicer's reader applies LPS -> RAS)."""
    node = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", name)
    _read_into(scene, node, path)
    node.CreateDefaultDisplayNodes()
    return node


def add_segmentation(scene, path, reference_volume, *, name: str):
    """``segmentation.nii.gz`` (uint8, 1 = prostate) -> a vtkMRMLSegmentationNode with one
    ``prostate`` segment on the reference volume's geometry."""
    import slicer

    labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", f"{name} labelmap")
    try:
        _read_into(scene, labelmap, path)
        seg = scene.AddNewNodeByClass("vtkMRMLSegmentationNode", name)
        seg.SetReferenceImageGeometryParameterFromVolumeNode(reference_volume)
        if not slicer.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(labelmap, seg):
            scene.RemoveNode(seg)
            raise ValueError(f"{path}: the labelmap could not be imported as a segmentation")
    finally:
        scene.RemoveNode(labelmap)
    seg.CreateDefaultDisplayNodes()
    if seg.GetSegmentation().GetNumberOfSegments() == 0:
        seg.GetSegmentation().AddEmptySegment("", SEGMENT_NAME)  # empty labelmap: keep a named segment
    add_prostate_segment(seg)
    return seg


def add_replay_browser(scene, sequences_logic, trajectory_sequence, frames_sequence=None, *, name: str = "DC2 replay"):
    """A browser that plays the trajectory; with ``frames_sequence``, the frames move along it.

    ``trajectory_sequence`` must hold, per frame, the transform that maps the frame
    node's own RAS placement to its reconstructed place (see
    ``results.replay_transforms``). ``sequences_logic`` is
    ``slicer.modules.sequences.logic()`` in Slicer, ``slicer.vtkSlicerSequencesLogic()``
    elsewhere.
    """
    browser = scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", name)
    _set_primary(browser, trajectory_sequence)
    if frames_sequence is not None:
        browser.AddSynchronizedSequenceNodeID(frames_sequence.GetID())
    sequences_logic.UpdateProxyNodesFromSequences(browser)
    if frames_sequence is not None:
        proxy = browser.GetProxyNode(frames_sequence)
        proxy.SetAndObserveTransformNodeID(browser.GetProxyNode(trajectory_sequence).GetID())
    return browser


def _set_primary(browser, sequence) -> None:
    # Slicer >= 5.8 calls it "primary", older releases (and slicer-core 5.13's wheel) "master".
    setter = getattr(browser, "SetAndObservePrimarySequenceNodeID", None) or browser.SetAndObserveMasterSequenceNodeID
    setter(sequence.GetID())


def attach_pose_transform(scene, image_device: str, transform_device: str) -> str:
    """Live mode: make the transform node of the live poses the parent of the image node, once both are in ``scene``.

    The nodes are found by name (Slicer names an incoming TRANSFORM's node, and an outgoing IMAGE's
    device, after the node). Returns ``"attached"`` (done now or before), ``"waiting"`` (one of them
    is not in the scene yet), or ``"kept"`` (the image already has another parent transform: left
    as it is, for the user to decide).
    """
    images = scene.GetNodesByClassByName("vtkMRMLVolumeNode", image_device)
    transforms = scene.GetNodesByClassByName("vtkMRMLTransformNode", transform_device)
    if images.GetNumberOfItems() == 0 or transforms.GetNumberOfItems() == 0:
        return "waiting"
    image, transform = images.GetItemAsObject(0), transforms.GetItemAsObject(0)
    parent = image.GetParentTransformNode()
    if parent is not None and parent.GetID() != transform.GetID():
        return "kept"
    if parent is None:
        image.SetAndObserveTransformNodeID(transform.GetID())
    return "attached"
