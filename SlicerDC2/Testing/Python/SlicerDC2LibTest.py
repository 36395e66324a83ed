"""SlicerDC2Lib against real MRML nodes: RAS placement of the volume, segmentation and trajectory,
and the Live mode's parent transform.

Runs in Slicer (ctest: ``py_SlicerDC2LibTest``) and in any Python with Kitware's
``slicer-core`` wheel (no Qt): ``tests/slicer/test_slicer_mrml.py`` runs this file
with the interpreter named by ``DC2_SLICER_PY``. Needs SimpleITK and numpy
(both ship with Slicer). Each test makes its own scene and files.
"""
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
import SimpleITK as sitk

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE.parent.parent))  # the SlicerDC2 module folder (for SlicerDC2Lib)

import slicer  # noqa: E402

from SlicerDC2Lib import export, nodes, results  # noqa: E402

F = np.diag([-1.0, -1.0, 1.0, 1.0])


def _rotation(ax, ay, az):
    a = np.deg2rad([ax, ay, az])
    cx, cy, cz = np.cos(a)
    sx, sy, sz = np.sin(a)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _write_image(path, array, *, spacing, origin, direction):
    img = sitk.GetImageFromArray(array)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(np.asarray(direction, float).ravel().tolist())
    sitk.WriteImage(img, str(path))
    return img


class SlicerDC2LibTest(unittest.TestCase):
    def setUp(self):
        self.scene = slicer.vtkMRMLScene()
        self.tmp = tempfile.TemporaryDirectory(prefix="SlicerDC2LibTest-")
        self.dir = Path(self.tmp.name)
        self.direction = _rotation(20, -35, 50)
        self.spacing = (0.4, 0.6, 0.9)
        self.origin = (12.5, -30.0, 7.25)
        vol = np.random.default_rng(0).random((7, 9, 11)).astype(np.float32)  # (nz, ny, nx)
        self.volume_path = self.dir / "volume.nii.gz"
        self.img = _write_image(self.volume_path, vol, spacing=self.spacing, origin=self.origin,
                                direction=self.direction)

    def tearDown(self):
        self.tmp.cleanup()

    def test_volume_node_ijk_to_ras_matches_itk_file(self):
        node = nodes.add_volume(self.scene, self.volume_path, name="v")
        expected = results.ijk_to_ras(results.read_geometry(self.volume_path))
        np.testing.assert_allclose(nodes.volume_ijk_to_ras(node), expected, atol=1e-4)
        # known point: voxel (i, j, k) is at LPS p in the file, at RAS (-x, -y, z) in Slicer
        ijk = (3, 5, 2)
        p_lps = np.array(self.img.TransformIndexToPhysicalPoint(ijk))
        p_ras = nodes.volume_ijk_to_ras(node) @ np.r_[ijk, 1.0]
        np.testing.assert_allclose(p_ras[:3], [-p_lps[0], -p_lps[1], p_lps[2]], atol=1e-4)
        self.assertEqual(slicer.util.arrayFromVolume(node).shape, (7, 9, 11))

    def test_set_ijk_to_ras_round_trip(self):
        node = self.scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "empty")
        m = results.ijk_to_ras(results.read_geometry(self.volume_path))
        nodes.set_volume_ijk_to_ras(node, m)
        np.testing.assert_allclose(node.GetSpacing(), self.spacing, atol=1e-6)
        np.testing.assert_allclose(nodes.volume_ijk_to_ras(node), m, atol=1e-9)

    def test_segmentation_is_prostate_on_the_volume_grid(self):
        lab = np.zeros((7, 9, 11), np.uint8)
        lab[2:5, 3:7, 4:9] = 1
        seg_path = self.dir / "segmentation.nii.gz"
        _write_image(seg_path, lab, spacing=self.spacing, origin=self.origin, direction=self.direction)
        volume = nodes.add_volume(self.scene, self.volume_path, name="v")
        seg = nodes.add_segmentation(self.scene, seg_path, volume, name="s")
        segmentation = seg.GetSegmentation()
        self.assertEqual(segmentation.GetNumberOfSegments(), 1)
        segment_id = segmentation.GetSegmentIdBySegmentName(nodes.SEGMENT_NAME)
        self.assertTrue(segment_id)
        segment = segmentation.GetSegment(segment_id)
        if hasattr(segment, "GetTerminology"):
            entry = segment.GetTerminology()
            self.assertIn("SCT^41216001^Prostate", entry)
            self.assertIn("SCT^91723000^Anatomical Structure", entry)
        self.assertEqual(self.scene.GetNodesByClass("vtkMRMLLabelMapVolumeNode").GetNumberOfItems(), 0)
        # back to a labelmap on the volume's grid: the same voxels
        out = self.scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", "check")
        import vtk

        ids = vtk.vtkStringArray()
        ids.InsertNextValue(segment_id)
        self.assertTrue(slicer.vtkSlicerSegmentationsModuleLogic.ExportSegmentsToLabelmapNode(seg, ids, out, volume))
        np.testing.assert_array_equal(slicer.util.arrayFromVolume(out) > 0, lab > 0)
        np.testing.assert_allclose(nodes.volume_ijk_to_ras(out), nodes.volume_ijk_to_ras(volume), atol=1e-6)

    def test_trajectory_sequence_places_points_like_the_lps_poses(self):
        rng = np.random.default_rng(1)
        poses_lps = np.tile(np.eye(4), (5, 1, 1))
        for t in range(5):
            poses_lps[t, :3, :3] = _rotation(*rng.uniform(-40, 40, 3))
            poses_lps[t, :3, 3] = rng.uniform(-20, 20, 3)
        poses_ras = results.poses_lps_to_ras(poses_lps)
        seq = nodes.add_transform_sequence(self.scene, poses_ras, name="traj")
        self.assertEqual(seq.GetNumberOfDataNodes(), 5)
        back = nodes.transforms_from_sequence(seq)
        np.testing.assert_allclose(back, poses_ras, atol=1e-12)
        q_lps = np.array([3.0, -4.0, 1.5, 1.0])  # a point in a frame's LPS-oriented image frame
        for t in range(5):
            np.testing.assert_allclose(back[t] @ (F @ q_lps), F @ (poses_lps[t] @ q_lps), atol=1e-9)

    def test_frames_from_sequence_and_their_lps_poses(self):
        seq = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "frames")
        sx, sy = 0.3, 0.45
        ijk_to_ras = np.eye(4)
        ijk_to_ras[:3, :3] = _rotation(10, 0, -25) @ np.diag([sx, sy, 1.0])
        ijk_to_ras[:3, 3] = [5.0, 6.0, -7.0]
        for t in range(4):
            v = slicer.vtkMRMLScalarVolumeNode()
            slicer.util.updateVolumeFromArray(v, np.full((1, 5, 8), t, np.uint8))
            nodes.set_volume_ijk_to_ras(v, ijk_to_ras)
            seq.SetDataNodeAtValue(v, str(t))
        arrays, spacing, mats = nodes.frames_from_sequence(seq)
        frames = export.frames_from_arrays(arrays)
        self.assertEqual(frames.shape, (4, 5, 8))
        np.testing.assert_array_equal(frames[:, 0, 0], [0, 1, 2, 3])
        np.testing.assert_allclose(spacing, (sx, sy), atol=1e-9)
        poses = export.frame_to_world_lps(mats, spacing)
        # pixel (row i, col j) is image-frame point (j*sx, i*sy, 0); its LPS world point is
        # the RAS point Slicer shows, flipped
        i, j = 3, 6
        p_lps = poses[0] @ np.array([j * sx, i * sy, 0.0, 1.0])
        p_ras = mats[0] @ np.array([j, i, 0.0, 1.0])
        np.testing.assert_allclose(p_lps, F @ p_ras, atol=1e-9)
        rot = poses[0][:3, :3]
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)

    def test_replay_browser_moves_frames_to_reconstructed_place(self):
        seq = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "frames")
        sx, sy = 0.5, 0.25
        frame_ijk = np.diag([sx, sy, 1.0, 1.0])  # Slicer's default for a new frame node
        for t in range(3):
            v = slicer.vtkMRMLScalarVolumeNode()
            slicer.util.updateVolumeFromArray(v, np.zeros((1, 4, 6), np.uint8))
            nodes.set_volume_ijk_to_ras(v, frame_ijk)
            seq.SetDataNodeAtValue(v, str(t))
        poses_lps = np.tile(np.eye(4), (3, 1, 1))
        poses_lps[:, 2, 3] = [0.0, 1.0, 2.0]  # 1 mm elevational steps
        poses_ras = results.poses_lps_to_ras(poses_lps)
        moves = results.replay_transforms(poses_ras, (sx, sy), frame_ijk)
        placement = nodes.add_transform_sequence(self.scene, moves, name="placement")
        logic = slicer.vtkSlicerSequencesLogic()
        logic.SetMRMLScene(self.scene)
        browser = nodes.add_replay_browser(self.scene, logic, placement, seq)
        proxy = browser.GetProxyNode(seq)
        self.assertIsNotNone(proxy.GetParentTransformNode())
        import vtk

        for t in range(3):
            browser.SetSelectedItemNumber(t)
            logic.UpdateProxyNodesFromSequences(browser)
            to_world = vtk.vtkMatrix4x4()
            proxy.GetParentTransformNode().GetMatrixTransformToWorld(to_world)
            placed = nodes.matrix_to_numpy(to_world) @ nodes.volume_ijk_to_ras(proxy)
            i, j = 2, 5
            expected = F @ (poses_lps[t] @ np.array([j * sx, i * sy, 0.0, 1.0]))
            np.testing.assert_allclose(placed @ np.array([j, i, 0.0, 1.0]), expected, atol=1e-9)

    def _igt_scene(self, n=5, h=40, w=30):
        """A SlicerIGT recording: 1 x 1 mm frames (an image from PLUS over OpenIGTLink) whose proxy sits
        under a static ImageToProbe calibration (the pixel scale), under the recorded ProbeToReference
        (the browser's primary sequence here), under a static ReferenceToRAS."""
        logic = slicer.vtkSlicerSequencesLogic()
        logic.SetMRMLScene(self.scene)
        images = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "Image_Reference-Sequence")
        tracker = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", "ProbeToReference-Sequence")
        probe = []
        for t in range(n):
            v = slicer.vtkMRMLScalarVolumeNode()
            slicer.util.updateVolumeFromArray(v, np.full((1, h, w), t, np.uint8))
            images.SetDataNodeAtValue(v, f"{0.05 * t:g}")
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = _rotation(3.0 * t, -2.0 * t, 1.0), [5.0 + 0.3 * t, -2.0, 40.0 + 0.9 * t]
            x = slicer.vtkMRMLLinearTransformNode()
            x.SetMatrixTransformToParent(nodes.numpy_to_matrix(m))
            tracker.SetDataNodeAtValue(x, f"{0.05 * t:g}")
            probe.append(m)
        browser = self.scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Image_Reference")
        nodes._set_primary(browser, tracker)
        browser.AddSynchronizedSequenceNodeID(images.GetID())
        logic.UpdateProxyNodesFromSequences(browser)
        cal = np.eye(4)
        cal[:3, :3], cal[:3, 3] = _rotation(0, 10, 85) @ np.diag([0.3, 0.25, 1.0]), [-4.0, 2.0, 1.0]
        ref = np.eye(4)
        ref[:3, :3], ref[:3, 3] = _rotation(0, 0, 180), [100.0, 20.0, -30.0]
        statics = []
        for name, m in (("ImageToProbe", cal), ("ReferenceToRAS", ref)):
            node = self.scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", name)
            node.SetMatrixTransformToParent(nodes.numpy_to_matrix(m))
            statics.append(node)
        proxy, proxy_tracker = browser.GetProxyNode(images), browser.GetProxyNode(tracker)
        proxy.SetAndObserveTransformNodeID(statics[0].GetID())
        statics[0].SetAndObserveTransformNodeID(proxy_tracker.GetID())
        proxy_tracker.SetAndObserveTransformNodeID(statics[1].GetID())
        return logic, browser, images, tracker, np.stack([ref @ p @ cal for p in probe])

    def test_image_chain_of_a_slicerigt_scene_composes_every_transform_per_frame(self):
        logic, browser, images, tracker, shown = self._igt_scene()
        browser.SetSelectedItemNumber(2)
        logic.UpdateProxyNodesFromSequences(browser)
        proxy = browser.GetProxyNode(images)
        chain = nodes.image_chain(proxy, browser, images, logic)
        tracker_name = browser.GetProxyNode(tracker).GetName()
        self.assertEqual(chain.transforms, (("ImageToProbe", False), (tracker_name, True), ("ReferenceToRAS", False)))
        np.testing.assert_allclose(chain.to_world, shown, atol=1e-9)
        self.assertEqual(browser.GetSelectedItemNumber(), 2)  # the user's frame is shown again
        np.testing.assert_array_equal(slicer.util.arrayFromVolume(proxy)[0, 0, 0], 2)
        arrays, ijk, seq, chain2 = nodes.input_frames(browser, logic)
        self.assertEqual(seq.GetID(), images.GetID())
        np.testing.assert_allclose(chain2.to_world, shown, atol=1e-9)
        g = export.frame_geometry(ijk, chain.to_world, height=40, name="Image_Reference",
                                  transforms=chain.transforms, use_tracking=True)
        np.testing.assert_allclose(g.spacing, (0.3, 0.25), rtol=1e-9)
        for t in range(len(shown)):  # pixel (row 31, col 7): where dc2 poses it is where Slicer shows it
            np.testing.assert_allclose(g.poses_lps[t] @ [7 * 0.3, 31 * 0.25, 0, 1], F @ shown[t] @ [7, 31, 0, 1],
                                       atol=1e-9)

    def test_image_chain_takes_other_browsers_transforms_as_they_are_and_says_so(self):
        logic, browser, images, tracker, shown = self._igt_scene()
        browser.RemoveSynchronizedSequenceNode(images.GetID())  # the tracker plays in its own browser ...
        frames_browser = self.scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "frames only")
        nodes._set_primary(frames_browser, images)  # ... and the images in another
        logic.UpdateProxyNodesFromSequences(frames_browser)
        proxy = frames_browser.GetProxyNode(images)
        proxy.SetAndObserveTransformNodeID(self.scene.GetFirstNodeByName("ImageToProbe").GetID())
        browser.SetSelectedItemNumber(1)
        logic.UpdateProxyNodesFromSequences(browser)
        chain = nodes.image_chain(proxy, frames_browser, images, logic)
        self.assertFalse(any(r for _, r in chain.transforms))
        self.assertEqual(chain.to_world.shape, (1, 4, 4))
        np.testing.assert_allclose(chain.to_world[0], shown[1], atol=1e-9)
        self.assertTrue(any("played by the sequence browser" in n for n in chain.notes), chain.notes)

    def test_live_poses_become_the_image_nodes_parent_transform(self):
        """What OpenIGTLinkIF makes of a dc2 live stream: the image node (named after its IMAGE device)
        and, at the first TRANSFORM, a linear transform node named after the transform device."""
        import vtk

        attach = nodes.attach_pose_transform
        self.scene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", "Image_Reference")  # same name, not an image
        image = self.scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Image_Reference")
        a = np.eye(4)
        a[:3, :3], a[:3, 3] = _rotation(10, 20, 30) @ np.diag([0.3, 0.4, 1.0]), [5.0, -20.0, 3.0]
        nodes.set_volume_ijk_to_ras(image, a)
        self.assertEqual(attach(self.scene, "Image_Reference", "DC2ImageToReference"), "waiting")
        pose = self.scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "DC2ImageToReference")
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = _rotation(0, 5, -3), [1.0, 2.0, 0.5]
        pose.SetMatrixTransformToParent(nodes.numpy_to_matrix(t))
        self.assertEqual(attach(self.scene, "Image_Reference", "DC2ImageToReference"), "attached")
        self.assertEqual(image.GetParentTransformNode().GetID(), pose.GetID())
        self.assertEqual(attach(self.scene, "Image_Reference", "DC2ImageToReference"), "attached")
        # Slicer now shows voxel ijk at T @ A @ ijk, the point dc2 live meant (docs/live.md)
        to_world = vtk.vtkMatrix4x4()
        image.GetParentTransformNode().GetMatrixTransformToWorld(to_world)
        ijk = np.array([7.0, 3.0, 0.0, 1.0])
        np.testing.assert_allclose(nodes.matrix_to_numpy(to_world) @ nodes.volume_ijk_to_ras(image) @ ijk,
                                   t @ a @ ijk, atol=1e-9)
        # an image that already has another parent (e.g. a tracker's) is left as it is
        other = self.scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "US")
        tracker = self.scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "ProbeToTracker")
        other.SetAndObserveTransformNodeID(tracker.GetID())
        self.assertEqual(attach(self.scene, "US", "DC2ImageToReference"), "kept")
        self.assertEqual(other.GetParentTransformNode().GetID(), tracker.GetID())


if __name__ == "__main__":
    unittest.main()
