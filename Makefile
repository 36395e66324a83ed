# DC2: two commands for a newcomer: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OMP_WAIT_POLICY := PASSIVE

.PHONY: install demo test bench benchmark clean

install: $(STAMP)

# torch is pinned here: on this machine 2.13.0 is a local CPU wheel, and an unpinned
# torch would resolve to a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

demo: install
	$(BIN)/python -m dc2core.demo --out demo-output

test: install
	$(BIN)/python -m pytest -q tests

bench: install
	$(BIN)/python -m benchmarks.run --out docs/benchmarks.md

benchmark: install
	$(BIN)/python -m benchmarks.paper_tables --config small --out docs/results.md

clean:
	rm -rf $(VENV) demo-output .pytest_cache
