# Runs inside Slicer's Python (ctest -R py_SlicerDC2Lib): the SlicerDC2Lib helpers
# against real MRML nodes, without the GUI and without dc2's model.
slicer_add_python_unittest(SCRIPT SlicerDC2LibTest.py)
