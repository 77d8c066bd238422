# Everything installs into ./.venv: torch 2.13.0 (CPU) first, then kcfed with its dev extras.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.kcfed-installed

.PHONY: install demo test test-fast lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

## The main job: a whole federation on simulated factories, on loopback.
demo: $(STAMP)
	$(BIN)/kcfed-sim demo

## Every test, the slow multi-process ones included (what CI runs).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -m "slow or not slow"

## The fast suite only (unit tests and quick CLI checks).
test-fast: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) demo-out .pytest_cache
