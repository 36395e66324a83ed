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
