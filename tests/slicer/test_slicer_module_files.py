"""Static checks of the Slicer module files that need no Slicer: the .ui widgets the code uses
exist, the GUI binds to real parameter-node fields, CMake installs every script and resource."""
import ast
import re
import xml.etree.ElementTree as ET

import cv2
from slicer_testlib import MODULE_DIR, REPO

MODULE = MODULE_DIR / "SlicerDC2.py"
UI = MODULE_DIR / "Resources" / "UI" / "SlicerDC2.ui"


def _parameter_fields():
    tree = ast.parse(MODULE.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SlicerDC2ParameterNode")
    return {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign)}


def _ui():
    return ET.parse(UI).getroot()


def test_module_keeps_slicers_four_classes_and_stays_thin():
    tree = ast.parse(MODULE.read_text())
    classes = {n.name: [ast.unparse(b) for b in n.bases] for n in tree.body if isinstance(n, ast.ClassDef)}
    assert classes["SlicerDC2"] == ["ScriptedLoadableModule"]
    assert classes["SlicerDC2Widget"][0] == "ScriptedLoadableModuleWidget"
    assert classes["SlicerDC2Logic"] == ["ScriptedLoadableModuleLogic"]
    assert classes["SlicerDC2Test"] == ["ScriptedLoadableModuleTest"]
    assert len(MODULE.read_text().splitlines()) < 450
    assert "import torch" not in MODULE.read_text()


def test_ui_widgets_used_by_the_widget_exist():
    names = {w.get("name") for w in _ui().iter("widget")}
    used = set(re.findall(r"self\.ui\.(\w+)", MODULE.read_text()))
    assert used <= names, used - names


def test_gui_binds_only_to_parameter_node_fields():
    fields = _parameter_fields()
    bound = {}
    for w in _ui().iter("widget"):
        for prop in w.findall("property"):
            if prop.get("name") == "SlicerParameterName":
                bound[w.get("name")] = prop.find("string").text
    assert set(bound.values()) <= fields, set(bound.values()) - fields
    expected = {"inputNode", "inputFile", "pixelSpacing", "maskNode", "modelFile", "calibrationFile", "voxelSize",
                "stride", "sweepAngle", "orientationSensor", "device", "useTracking", "liveImageDevice", "liveTransformDevice", "liveFrames",
                "liveOutputFolder"}
    assert set(bound.values()) == expected


def test_every_node_selector_gets_the_scene_and_the_connector_selector_is_unbound():
    """A qMRMLNodeComboBox without a mrmlSceneChanged connection stays empty. The connector selector
    is not bound to the parameter node: its class (vtkMRMLIGTLConnectorNode) exists only with the
    SlicerOpenIGTLink extension, and the wrapper would need it imported to type the field."""
    combos = {w.get("name"): w for w in _ui().iter("widget") if w.get("class") == "qMRMLNodeComboBox"}
    fed = {c.find("receiver").text for c in _ui().iter("connection") if c.find("signal").text.startswith("mrmlSceneChanged")}
    assert set(combos) <= fed, set(combos) - fed
    connector = combos["liveConnectorSelector"]
    assert [s.text for s in connector.find("property[@name='nodeTypes']/stringlist")] == ["vtkMRMLIGTLConnectorNode"]
    assert not [p for p in connector.findall("property") if p.get("name") == "SlicerParameterName"]
    assert "IGTLConnector" not in MODULE.read_text().split("class SlicerDC2Widget")[0]  # not imported at module level


def test_device_choices_match_the_runner():
    from SlicerDC2Lib.runner import DEVICES

    combo = next(w for w in _ui().iter("widget") if w.get("name") == "deviceComboBox")
    items = [i.find("property/string").text for i in combo.findall("item")]
    assert tuple(items) == DEVICES


def test_cmake_lists_every_script_and_resource():
    cmake = (MODULE_DIR / "CMakeLists.txt").read_text()
    for py in sorted((MODULE_DIR / "SlicerDC2Lib").glob("*.py")):
        assert f"${{MODULE_NAME}}Lib/{py.name}" in cmake, py.name
    assert "Resources/Icons/${MODULE_NAME}.png" in cmake and "Resources/UI/${MODULE_NAME}.ui" in cmake
    assert "slicerMacroBuildScriptedModule" in cmake and "WITH_GENERIC_TESTS" in cmake
    top = (REPO / "CMakeLists.txt").read_text()
    for key in ("project(SlicerDC2)", "find_package(Slicer REQUIRED)", "include(${Slicer_USE_FILE})",
                "add_subdirectory(SlicerDC2)", "include(${Slicer_EXTENSION_GENERATE_CONFIG})",
                "include(${Slicer_EXTENSION_CPACK})"):
        assert key in top, key


def test_icon_is_a_128_pixel_png():
    img = cv2.imread(str(MODULE_DIR / "Resources" / "Icons" / "SlicerDC2.png"), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape[:2] == (128, 128)


def test_module_lib_loads_before_dc2core_is_installed(tmp_path):
    """In a Slicer whose Python has no dc2core yet (its first use asks to install it), the module
    must still load: SlicerDC2Lib takes dc2core's pure-Python options and errors from the checkout
    beside it, and importing them pulls in neither numba nor torch (which Slicer does not have).
    Simulated with ``python -S`` (no .pth files, so the editable dc2core install is invisible) and
    site-packages on the path for numpy only."""
    import subprocess
    import sys
    import sysconfig

    code = ("import sys; sys.path.insert(0, sys.argv[1]); sys.path.append(sys.argv[2]); "
            "import SlicerDC2Lib.runner, SlicerDC2Lib.live, SlicerDC2Lib.results, SlicerDC2Lib.export; "
            "import dc2core.options as o; print(o.__file__); "
            "print(sorted(m for m in ('numba', 'torch', 'onnxruntime', 'cv2') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-S", "-c", code, str(MODULE_DIR), sysconfig.get_paths()["purelib"]],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    origin, heavy = r.stdout.strip().splitlines()[-2:]
    assert origin == str(REPO / "dc2core" / "options.py")
    assert heavy == "[]"
