# Refit: `make demo` runs the main job end to end, `make test` the whole suite. Both install into .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pytest arguments, e.g. `make test PYTEST_ARGS="-k geometry"`
PYTEST_ARGS ?=
# pytest-xdist: 3 worker processes on 2 cores (most tests wait on servers and subprocesses), each module
# whole on one worker so that its module-scoped servers start once, handed out in collection order
# (tests/conftest.py: the slowest first, the CAD modules last). `make test PYTEST_XDIST=` runs serially.
PYTEST_XDIST ?= -n 3 --dist loadfile --no-loadscope-reorder

.PHONY: install demo demo-serve test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Reinstall only when the project's metadata changed. torch is pinned to the CPU build that lies
# on this machine's disk first, so that the range in pyproject does not pull a CUDA build.
$(STAMP): pyproject.toml setup.py | $(BIN)/python
	$(BIN)/pip install -q "torch==2.13.0" || $(BIN)/pip install -q "torch>=2.4,<2.14"
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/python -m app.demo

# the dashboard on the last demo's data (data/demo/), with the demo's key, until Ctrl-C
demo-serve: install
	$(BIN)/python -m app.demo serve

test: install
	bash scripts/test-deps.sh
	$(BIN)/python -m pytest $(PYTEST_XDIST) $(PYTEST_ARGS)

bench: install
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
