# DC2: two commands for a newcomer: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Kitware's slicer-core wheel (Slicer's MRML scene without Qt) pins vtk==9.6.2, so the test of
# the Slicer module against real MRML nodes uses a venv of its own.
SLICER_VENV := .venv-slicer
SLICER_STAMP := $(SLICER_VENV)/.installed
export OMP_WAIT_POLICY := PASSIVE

.PHONY: install install-slicer-test demo test bench benchmark weights weights-speckle clean

install: $(STAMP)

# torch is pinned here: on this machine 2.13.0 is a local CPU wheel, and an unpinned
# torch would resolve to a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install-slicer-test: $(SLICER_STAMP)

$(SLICER_STAMP):
	$(PY) -m venv $(SLICER_VENV)
	$(SLICER_VENV)/bin/pip install -q slicer-core==5.13.31053.0 SimpleITK numpy
	touch $(SLICER_STAMP)

demo: install
	$(BIN)/python -m dc2core.demo --out demo-output

test: install install-slicer-test
	DC2_SLICER_PY=$(abspath $(SLICER_VENV))/bin/python $(BIN)/python -m pytest -q tests

bench: install
	$(BIN)/python -m benchmarks.run --out docs/benchmarks.md

benchmark: install
	$(BIN)/python -m benchmarks.paper_tables --config small --out docs/results.md

# The bundled motion model (dc2core/weights/README.md records the run that made the shipped file).
WEIGHTS_DATA ?= data/bundled
weights: install
	$(BIN)/dc2 simulate-dataset --out $(WEIGHTS_DATA) --patients 48 --sweeps-per-patient 1 --seed 2023 \
	    --frames 80 140 --height 240 --width 320 --workers 2
	$(BIN)/dc2 train --data $(WEIGHTS_DATA) --preset small --config dc2core/weights/dc2net_small.toml \
	    --epochs $(or $(EPOCHS),16) --seed 0 --out runs/bundled
	cp runs/bundled/best.safetensors dc2core/weights/dc2net_small.safetensors
	$(BIN)/dc2 export-onnx --overwrite dc2core/weights/dc2net_small.safetensors

# The bundled speckle-net (learned out-of-plane motion on native-resolution patches, issue #13;
# dc2core/weights/README.md): its data (36 simulated sweeps of 480 x 640) and dc2 train-speckle.
# Trained with the registration at full resolution; shipped with it on a 320-pixel grid (87 against
# 54 frames/s, the same drift: docs/evaluation.md).
SPECKLE_WORK ?= benchmark-work/speckle
weights-speckle: install
	$(BIN)/python -m benchmarks.speckle_net --work $(SPECKLE_WORK) --out $(SPECKLE_WORK)/unused.md --train-only
	$(BIN)/python -c "import shutil; [shutil.copyfile('$(SPECKLE_WORK)/speckle-net/speckle' + s, 'dc2core/weights/speckle_net' + s) for s in ('.safetensors', '.json')]"
	$(BIN)/python -c "import json, pathlib; p = pathlib.Path('dc2core/weights/speckle_net.json'); d = json.loads(p.read_text()); d['weights'] = 'speckle_net.safetensors'; d['registration']['max_side'] = 320; p.write_text(json.dumps(d, indent=2))"
	$(BIN)/python -c "from dc2core.estimators import load_estimator; load_estimator('dc2core/weights/speckle_net.json').export_onnx('dc2core/weights/speckle_net.safetensors')"

clean:
	rm -rf $(VENV) $(SLICER_VENV) demo-output .pytest_cache
