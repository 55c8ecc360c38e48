# Quick start: `make demo` runs the main job, `make test` runs lint and the test suite.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-quick test-storm lint format bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first, pinned: a range that admits a newer release pulls a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,s3]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/qgmg demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Three test processes on a 2-core machine: the longest files mostly wait on Ray clusters,
# subprocesses and servers, so a third process fills the cores they leave idle (on a 2-core
# Zen 2: 812 s with two, 711 s with three). One process per test file, so module fixtures are
# built once; the longest files start first (tests/conftest.py orders them), in that order.
TEST_WORKERS ?= 3
test: lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15 -m "not storm"

# The tests not marked slow (no whole pipeline runs, clusters or storms): a change's first check.
test-quick: lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not slow and not storm"

# One generation storm on a two-node cluster over a faulting S3 (benchmarks.chaos runs many).
test-storm: $(STAMP)
	$(BIN)/python -m pytest -q -m storm

bench: $(STAMP)
	$(BIN)/python -m benchmarks.sim --json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
