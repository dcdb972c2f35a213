# ChicGrasp: `make install` builds .venv from the repo's own files; `make test` runs the suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test test-all bench system-deps clean-venv

system-deps:
	bash scripts/install_system_deps.sh

$(VENV)/.installed: setup.py
	bash scripts/install_system_deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip wheel setuptools
	$(BIN)/python -m pip install -q -e '.[dev,real]'
	touch $@

install: $(VENV)/.installed

# Default suite: everything not marked slow (well under 20 minutes on 2 CPU cores).
test: install
	WANDB_MODE=disabled $(BIN)/python -m pytest -q -m "not slow" tests

# Everything, slow end-to-end runs included.
test-all: install
	WANDB_MODE=disabled $(BIN)/python -m pytest -q tests

bench: install
	$(BIN)/python benchmarks/bench_replay_buffer.py

clean-venv:
	rm -rf $(VENV)
