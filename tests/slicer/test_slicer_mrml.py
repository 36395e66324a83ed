"""SlicerDC2Lib against real MRML nodes, in a Python with Kitware's slicer-core wheel.

slicer-core pins vtk==9.6.2, so it lives in its own venv, outside the repo::

    python3.11 -m venv /tmp/slicer-venv
    /tmp/slicer-venv/bin/pip install slicer-core SimpleITK numpy      # ~30 s, 1.3 GB here
    DC2_SLICER_PY=/tmp/slicer-venv/bin/python .venv/bin/python -m pytest tests/slicer

The test runs ``SlicerDC2/Testing/Python/SlicerDC2LibTest.py`` -- the same file
ctest runs inside Slicer -- with that interpreter: volume and segmentation loaded
by Slicer's own reader must sit where the ITK file says (IJKToRAS), the
trajectory sequence and the replay browser must place frames as dc2 posed them,
the transforms above a SlicerIGT recording's image compose per frame.

``slicer_core_module.py`` (beside this file) runs SlicerDC2.py's own logic there on a
SlicerIGT scene (frames, pixel scale and poses from the whole transform chain, the
placeholder refusal, the Pixel spacing / Calibration fields, the export dc2 reads back,
the replay) and a real ``dc2 compound`` child started by the module (this Python).
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest
from slicer_testlib import MODULE_DIR, REPO

SLICER_PY = os.environ.get("DC2_SLICER_PY")
TEST_FILE = MODULE_DIR / "Testing" / "Python" / "SlicerDC2LibTest.py"


@pytest.mark.skipif(not SLICER_PY, reason="set DC2_SLICER_PY to a Python with the slicer-core wheel (see module docstring)")
def test_slicer_dc2_lib_against_real_mrml_nodes():
    if not Path(SLICER_PY).exists():
        pytest.fail(f"DC2_SLICER_PY={SLICER_PY} does not exist")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    r = subprocess.run([SLICER_PY, "-m", "unittest", "-v", TEST_FILE.stem], cwd=TEST_FILE.parent,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert "OK" in r.stderr


@pytest.mark.skipif(not SLICER_PY, reason="set DC2_SLICER_PY to a Python with the slicer-core wheel (see module docstring)")
def test_slicer_dc2_logic_on_a_slicerigt_scene():
    if not Path(SLICER_PY).exists():
        pytest.fail(f"DC2_SLICER_PY={SLICER_PY} does not exist")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PYTHONPATH=str(REPO), DC2_PYTHON=sys.executable)  # dc2core of this checkout, in both Pythons
    here = Path(__file__).resolve().parent
    r = subprocess.run([SLICER_PY, "-m", "unittest", "-v", "slicer_core_module"], cwd=here, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert "OK" in r.stderr and "skipped" not in r.stderr


def _compound_a_sphere(tmp_path, *flags, frames: int):
    """``dc2 compound`` (a process) of a tracked sweep through tests/test_compounding.py's sphere, its
    masks given: the output folder."""
    sys.path.insert(0, str(REPO / "tests"))
    from test_compounding import sphere_sweep

    from dc2core.io import write_plus_metafile

    sweep, _ = sphere_sweep(t=frames, step=0.4)
    rec = write_plus_metafile(sweep, tmp_path / "case.igs.mha", write_masks=True)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "dc2core", "compound", str(rec), "--out", str(out), *flags,
                        "--progress-format", "none"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def _in_slicer(script: str, *args) -> str:
    """Run ``script`` with slicer-core's Python (its own VTK: none of this checkout's paths); its stdout."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    r = subprocess.run([SLICER_PY, "-c", script, *map(str, args)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r.stdout


_READ_SEGMENTATION = """
import sys
from slicer import vtkMRMLScene, vtkMRMLSegmentationNode, vtkMRMLSegmentationStorageNode
import vtk
from vtk.util.numpy_support import vtk_to_numpy
scene = vtkMRMLScene()
seg, st = vtkMRMLSegmentationNode(), vtkMRMLSegmentationStorageNode()
scene.AddNode(seg); scene.AddNode(st)
st.SetFileName(sys.argv[1])
assert st.ReadData(seg) == 1, "Slicer's segmentation reader refused the file"
s = seg.GetSegmentation()
lm = s.GetNthSegment(0).GetRepresentation("Binary labelmap")
print(s.GetNumberOfSegments(), s.GetNthSegment(0).GetName(), int((vtk_to_numpy(lm.GetPointData().GetScalars()) > 0).sum()))
"""


@pytest.mark.skipif(not SLICER_PY, reason="set DC2_SLICER_PY to a Python with the slicer-core wheel (see module docstring)")
def test_an_nrrd_segmentation_is_a_slicer_segmentation(tmp_path):
    """`--format nrrd` writes segmentation.nrrd with Slicer's segmentation header fields, so that Add
    Data loads it as a Segmentation with one `prostate` segment (a plain labelmap loads as a grey
    volume); Slicer's own storage node reads it, with every voxel of the labelmap."""
    import numpy as np

    from dc2core.io.itk import read_image

    out = _compound_a_sphere(tmp_path, "--format", "nrrd", frames=30)
    head = (out / "segmentation.nrrd").read_bytes().split(b"\n\n")[0].decode()
    assert "Segment0_Name:=prostate" in head and "Segment0_LabelValue:=1" in head
    assert "Segment0_ID" not in (out / "volume.nrrd").read_bytes().split(b"\n\n")[0].decode()
    labels = read_image(out / "segmentation.nrrd")[0]
    n, name, voxels = _in_slicer(_READ_SEGMENTATION, out / "segmentation.nrrd").split()
    assert (int(n), name, int(voxels)) == (1, "prostate", int(np.count_nonzero(labels == 1))) and int(voxels) > 0


_READ_MODEL = """
import sys
from slicer import vtkMRMLScene, vtkMRMLModelNode, vtkMRMLModelStorageNode, vtkMRMLStorageNode
from vtk.util.numpy_support import vtk_to_numpy
import numpy as np
scene = vtkMRMLScene()
model, st = vtkMRMLModelNode(), vtkMRMLModelStorageNode()
scene.AddNode(model); scene.AddNode(st)
st.SetFileName(sys.argv[1])
assert st.ReadData(model) == 1, "Slicer's model reader refused the file"
np.save(sys.argv[2], vtk_to_numpy(model.GetPolyData().GetPoints().GetData()))
print(st.GetCoordinateSystem() == vtkMRMLStorageNode.CoordinateSystemLPS, model.GetPolyData().GetNumberOfPolys())
"""


@pytest.mark.skipif(not SLICER_PY, reason="set DC2_SLICER_PY to a Python with the slicer-core wheel (see module docstring)")
def test_the_prostate_surface_loads_in_slicer_where_the_segmentation_is(tmp_path):
    """prostate_surface.vtk, read by Slicer's own model storage node, is taken as LPS (its header's
    SPACE=LPS) and placed in RAS on the sphere the sweep imaged: Slicer shows it on the volume."""
    import numpy as np
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy
    sys.path.insert(0, str(REPO / "tests"))
    from test_compounding import CENTRE, RADIUS

    out = _compound_a_sphere(tmp_path, "--voxel-size", "0.5", frames=40)

    lps_detected, polys = _in_slicer(_READ_MODEL, out / "prostate_surface.vtk", tmp_path / "ras.npy").split()
    assert lps_detected == "True" and int(polys) > 100
    ras = np.load(tmp_path / "ras.npy")
    reader = vtk.vtkPolyDataReader()
    reader.SetFileName(str(out / "prostate_surface.vtk"))
    reader.Update()
    lps = vtk_to_numpy(reader.GetOutput().GetPoints().GetData())
    np.testing.assert_allclose(ras, lps * [-1, -1, 1], atol=1e-4)  # Slicer's LPS -> RAS, nothing else
    dist = np.linalg.norm(ras - CENTRE * [-1, -1, 1], axis=1)
    assert abs(dist.mean() - RADIUS) < 0.25 and dist.max() - dist.min() < 1.5
