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

.PHONY: install install-slicer-test demo test bench benchmark clean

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

clean:
	rm -rf $(VENV) $(SLICER_VENV) demo-output .pytest_cache
