"""MRML-level helpers: read frames out of Slicer nodes, build the result nodes.

These use only Slicer's MRML classes and ``slicer.util`` array helpers (no
``slicer.app``, no Qt), so they run both inside Slicer and under Kitware's
``slicer-core`` wheel, where ``tests/slicer/test_slicer_mrml.py`` checks them
against real ``vtkMRMLScalarVolumeNode`` / ``vtkMRMLSequenceNode`` objects.
"""
from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True, eq=False)  # holds an array: compared by identity
class ImageChain:
    """The transforms above an image node and its transform to world at each frame (:func:`image_chain`).

    Attributes:
        to_world: (T, 4, 4) RAS, the image node's parent to world at each frame ((1, 4, 4) when no
            transform is recorded: the same for every frame); None when the image has no parent.
        transforms: ``(name, recorded)`` of each transform node above the image, from its parent up;
            ``recorded``: the browser plays it (a proxy node of one of its sequences), else it is
            taken as it is.
        notes: what the user should know (a transform of the chain played by another browser).
    """

    to_world: np.ndarray | None
    transforms: tuple[tuple[str, bool], ...] = ()
    notes: tuple[str, ...] = ()


def _matrix_to_world(transform_node, image_name: str) -> np.ndarray:
    import vtk

    if not transform_node.IsTransformToWorldLinear():
        raise ValueError(f"the transforms above {image_name!r} (from {transform_node.GetName()!r} up) are not all "
                         "linear: DC2 needs a linear transform from the image to world; harden or remove the "
                         "non-linear one")
    m = vtk.vtkMatrix4x4()
    transform_node.GetMatrixTransformToWorld(m)
    return matrix_to_numpy(m)


def image_chain(node, browser=None, sequence=None, sequences_logic=None) -> ImageChain:
    """Every transform above ``node`` and the image's transform to world at each frame of ``sequence``.

    ``node`` is a volume (all its transforms are static), or, with ``browser`` and ``sequence`` (a
    volume sequence the browser plays), that sequence's proxy node. Every transform node up the
    parent chain counts: one that is the proxy node of a sequence ``browser`` plays (a recorded
    ``ProbeToReference``) is taken at each frame's item, the others (a static ``ImageToProbe``
    calibration, a ``ReferenceToRAS``, a sequence whose playback is off) as they are. For frame
    ``k`` of ``sequence`` the browser selects that frame's index value and ``sequences_logic``
    (``slicer.modules.sequences.logic()`` in Slicer, a ``vtkSlicerSequencesLogic`` elsewhere)
    updates the proxy nodes, so ``GetMatrixTransformToWorld`` of the image's parent is what Slicer
    shows with that frame. The browser's selected item is restored afterwards.

    Raises:
        ValueError: a non-linear transform in the chain, a browser that is recording, a frame whose
            index value is not an item of the browser.
    """
    image = node.GetName()
    chain, parent = [], node.GetParentTransformNode()
    while parent is not None:
        chain.append(parent)
        parent = parent.GetParentTransformNode()
    if not chain:
        return ImageChain(None)
    played = [browser is not None and browser.GetSequenceNode(t) is not None
              and browser.GetPlayback(browser.GetSequenceNode(t)) for t in chain]  # playback off: stays as it is
    transforms = tuple((t.GetName(), r) for t, r in zip(chain, played))
    notes = []
    scene = node.GetScene()
    browsers = scene.GetNodesByClass("vtkMRMLSequenceBrowserNode") if scene is not None else None
    for i in range(browsers.GetNumberOfItems() if browsers is not None else 0):
        other = browsers.GetItemAsObject(i)
        for t, r in zip(chain, played):
            if not r and (browser is None or other.GetID() != browser.GetID()) and other.GetSequenceNode(t):
                notes.append(f"transform {t.GetName()!r} above {image!r} is played by the sequence browser "
                             f"{other.GetName()!r}, not by the image's: taken as it is now for every frame "
                             "(synchronize its sequence with the image's browser to take it per frame)")
    if not any(played):
        return ImageChain(_matrix_to_world(chain[0], image)[None], transforms, tuple(notes))
    if browser.GetRecordingActive():
        raise ValueError(f"the sequence browser {browser.GetName()!r} is recording: stop recording first")
    saved, out = browser.GetSelectedItemNumber(), []
    try:
        for k in range(sequence.GetNumberOfDataNodes()):
            value = sequence.GetNthIndexValue(k)
            if not browser.SetSelectedItemByIndexValue(value):
                raise ValueError(f"frame {k} of {sequence.GetName()!r} (index value {value!r}) is not an item of the "
                                 f"browser {browser.GetName()!r}: its recorded transforms cannot be matched to it")
            sequences_logic.UpdateProxyNodesFromSequences(browser)
            out.append(_matrix_to_world(chain[0], image))
    finally:
        browser.SetSelectedItemNumber(saved)
        sequences_logic.UpdateProxyNodesFromSequences(browser)
    return ImageChain(np.stack(out), transforms, tuple(notes))


def sensor_sweep_angle(browser, name: str, sequences_logic) -> float:
    """The angle (deg) an orientation sensor on the probe turned from the image sequence's first to its
    last frame, as ``browser`` recorded it: the transform sequence it plays whose proxy node is
    ``name`` (with or without ``Transform``; or whose sequence is ``NAME-Sequence``), e.g. the
    ``OrientationSensorToTracker`` PLUS streams over OpenIGTLink. The proxy's matrix to parent at the
    first and the last frame's index value (the browser's selection is restored), ``angle(R_a^T R_b)``:
    the same however the sensor is mounted, as ``dc2 reconstruct --orientation-sensor`` takes it.

    Raises:
        ValueError: not a sequence browser, no such transform, a reading that is not a rotation.
    """
    import vtk

    key = name.strip()
    key = key[: -len("Transform")] if key.endswith("Transform") and key != "Transform" else key
    if browser is None or not browser.IsA("vtkMRMLSequenceBrowserNode"):
        raise ValueError(f"Orientation sensor {name!r}: choose the sequence browser that recorded it as the input "
                         "(or a recording's file)")
    seqs, names, sensor = vtk.vtkCollection(), [], None
    browser.GetSynchronizedSequenceNodes(seqs, True)
    for i in range(seqs.GetNumberOfItems()):
        seq = seqs.GetItemAsObject(i)
        proxy = browser.GetProxyNode(seq)
        if proxy is None or not proxy.IsA("vtkMRMLLinearTransformNode"):
            continue
        names.append(proxy.GetName())
        if {proxy.GetName(), seq.GetName()} & {key, key + "Transform", f"{key}-Sequence", f"{key}Transform-Sequence"}:
            sensor = proxy
    if sensor is None:
        raise ValueError(f"orientation sensor {name!r}: the sequence browser {browser.GetName()!r} records no such "
                         f"transform (it records: {', '.join(names) or 'none'})")
    images = volume_sequence(browser)
    saved, rots = browser.GetSelectedItemNumber(), []
    try:
        for k in (0, images.GetNumberOfDataNodes() - 1):
            if not browser.SetSelectedItemByIndexValue(images.GetNthIndexValue(k)):
                raise ValueError(f"frame {k} of {images.GetName()!r} is not an item of the browser {browser.GetName()!r}")
            sequences_logic.UpdateProxyNodesFromSequences(browser)
            m = vtk.vtkMatrix4x4()
            sensor.GetMatrixTransformToParent(m)
            a = matrix_to_numpy(m)[:3, :3]
            if not np.isfinite(a).all():  # before the SVD, which never returns on an infinite matrix
                raise ValueError(f"{sensor.GetName()!r} at frame {k} is not a rotation (non-finite values): not an "
                                 "orientation sensor's reading")
            u, sv, vt = np.linalg.svd(a)
            if sv.min() < 1e-6 * max(sv.max(), 1e-300) or np.linalg.det(u @ vt) < 0:
                raise ValueError(f"{sensor.GetName()!r} at frame {k} is not a rotation: not an orientation sensor's "
                                 "reading")
            rots.append(u @ vt)
    finally:
        browser.SetSelectedItemNumber(saved)
        sequences_logic.UpdateProxyNodesFromSequences(browser)
    return float(np.degrees(np.arccos(np.clip((np.trace(rots[0].T @ rots[1]) - 1.0) / 2.0, -1.0, 1.0))))


def given_angle(sweep_angle: float, sensor: str, node, sequences_logic) -> tuple[float | None, str | None]:
    """(the ``--sweep-angle``, the ``--orientation-sensor``) of the module's *Sweep angle* (0 = unknown)
    and *Orientation sensor* ("" = none) fields: an input file's sensor is read by dc2 (``node``
    None); a sequence browser's angle is read here (:func:`sensor_sweep_angle`).

    Raises:
        ValueError: both fields given, or the sensor's errors.
    """
    sensor = (sensor or "").strip() or None
    if sensor is not None and sweep_angle:
        raise ValueError("give the Sweep angle or the Orientation sensor to read it from, not both")
    if sensor is None or node is None:
        return (sweep_angle or None), sensor
    return sensor_sweep_angle(node, sensor, sequences_logic), None


def volume_sequence(browser):
    """The first image-volume sequence that ``browser`` plays (its primary or a synchronized one)."""
    import vtk

    seqs = vtk.vtkCollection()
    browser.GetSynchronizedSequenceNodes(seqs, True)
    for i in range(seqs.GetNumberOfItems()):
        seq = seqs.GetItemAsObject(i)
        item = seq.GetNthDataNode(0) if seq.GetNumberOfDataNodes() else None
        if item is not None and item.IsA("vtkMRMLVolumeNode"):
            return seq
    raise ValueError(f"sequence browser {browser.GetName()!r} plays no image sequence")


def input_frames(node, sequences_logic=None):
    """A browser or a volume (its slices are the frames) -> (arrays, (T, 4, 4) frame IJKToRAS,
    the image sequence or None, :class:`ImageChain` or None).

    The chain (the image's transforms to world per frame, :func:`image_chain`) only with
    ``sequences_logic``; masks need the arrays alone.
    """
    import slicer.util

    if node.IsA("vtkMRMLSequenceBrowserNode"):
        seq = volume_sequence(node)
        arrays, _, ijk = frames_from_sequence(seq)
        proxy = node.GetProxyNode(seq)
        chain = None if sequences_logic is None else (
            ImageChain(None) if proxy is None else image_chain(proxy, node, seq, sequences_logic))
        return arrays, ijk, seq, chain
    arrays = np.array(slicer.util.arrayFromVolume(node))  # (K, J, I)
    ijk = np.tile(volume_ijk_to_ras(node), (arrays.shape[0], 1, 1))
    return arrays, ijk, None, None if sequences_logic is None else image_chain(node)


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
