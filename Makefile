# Two commands on a fresh machine: `make demo` (main job end to end) and `make test`.
PYTHON ?= python3
VENV := .venv
# Test processes (pytest-xdist); each test file runs whole in one of them (module fixtures stay shared).
TEST_WORKERS ?= 2
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench venv clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,bench,experiments,dask]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m experiments.demo

test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/inference.py

clean:
	rm -rf $(VENV)
