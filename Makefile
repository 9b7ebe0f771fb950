# `make train` and `make test` do all the set-up on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: train test test-fast install clean

train: $(STAMP)
	$(BIN)/python cleanrl_style/ddqn.py cartpole

# every test, on every core (pytest-xdist); the tests that start a Ray instance take turns (--dist loadgroup)
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadgroup

# the tests of under half a second each, on every core, for the edit-test loop; `make test` runs them all
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n auto -m "not slow"

install: $(STAMP)

# torch is installed first and pinned: left to the resolver it pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install torch==2.13.0
	$(BIN)/python -m pip install -e ".[dev]"
	touch $(STAMP)

clean:
	rm -rf $(VENV)
