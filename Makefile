# Two commands: `make train` sets up and trains PPG on AntBulletEnv-v0; `make test` sets up and runs the tests.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch is pinned to the CPU build that these machines install from their local wheel set;
# an unpinned torch pulls a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: train test setup bench

$(BIN)/ppg-viz: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/ppg-viz

train: setup
	$(BIN)/ppg-viz train --env AntBulletEnv-v0 $(ARGS)

test: setup
	$(BIN)/ruff check .
	$(BIN)/pytest

bench: setup
	$(BIN)/pip install --quiet -e '.[bench]'
	$(BIN)/python bench/throughput.py --env AntBulletEnv-v0
