# Two entry points: `make run` (the default UDWER job) and `make test` (lint, type check, Chromium for the
# browser tests, then every test).
# `make test-fast` runs the unit and in-process tests only (no `system` or `simulation` marker), in under a
# minute; `make test-sim` the simulated fault scenarios and two learning runs (LayerNorm, thrifty) on the in-memory bus.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
ARGS ?=

.PHONY: setup run test test-fast test-sim lint typecheck browser clean

$(BIN)/udwer: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test]'
	touch $@

setup: $(BIN)/udwer

run: setup
	$(BIN)/udwer run $(ARGS)

lint: setup
	$(BIN)/ruff check .

typecheck: setup
	$(BIN)/mypy

# Finds Chromium or installs it (apt as root, else Playwright's); never fails: without one the browser tests do.
browser: setup
	$(BIN)/python tests/browser.py

test: lint typecheck browser
	$(BIN)/python -m pytest $(ARGS)

test-fast: setup
	$(BIN)/python -m pytest -m "not system and not simulation" $(ARGS)

test-sim: setup
	$(BIN)/python -m pytest -m simulation $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info .mypy_cache
