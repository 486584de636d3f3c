# Everything a fresh machine needs: `make demo` runs the whole distributed
# system on a simulated hallway, `make test` runs the test suite. Both create
# the virtual environment from pyproject.toml when it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv warm demo test clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,torch,serial,viz,onnx,lidar]'
	touch $(STAMP)

venv: $(STAMP)

# Compile the numba kernels once (cached on disk; a second or two when warm).
warm: $(STAMP)
	$(BIN)/python -m sapcope.warmup

demo: warm
	$(BIN)/sapcope demo --scenario 6p --out runs/demo

# Two workers; a test that times real processes never runs beside another one that does
# unless both only assert outcomes (tests/conftest.py: real-time levels, locks and work
# chains). TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2

test: warm
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

clean:
	rm -rf $(VENV) runs .pytest_cache
