# make demo: set up everything, run the pipeline on the bundled objects, write reports/index.html
# make test: set up everything, run the test suite
# make bench: set up everything, run the benchmarks into reports/benchmarks/ (with the three sweeps
#   over every bundled object; reports/benchmarks/index.md lists each one's wall time);
#   make bench-quick: the same without the sweeps
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup system-deps demo test test-fast bench bench-quick clean

setup: $(VENV)/.installed system-deps

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e ".[dev,ray,qp]"
	touch $@

system-deps:
	bash scripts/install_system_deps.sh

demo: setup
	$(VENV)/bin/contactgrasp batch --params demo.toml --jobs 2

test: setup
	$(PY) -m pytest -q -p no:cacheprovider --durations=15

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

bench: setup
	$(PY) -m benchmarks.run_all

bench-quick: setup
	$(PY) -m benchmarks.run_all --quick

# The committed reports (benchmarks/, paper_tables.*) stay; make's own outputs go.
clean:
	rm -rf runs reports/index.html
	find reports -mindepth 1 -maxdepth 1 -type d ! -name benchmarks -exec rm -rf {} +
