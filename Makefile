# Two entry points: `make run` (the default UDWER job) and `make test` (lint, Chromium for the browser tests,
# then every test).
# `make test-fast` runs the unit and in-process tests only (no `system` marker), in under a minute.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
ARGS ?=

.PHONY: setup run test test-fast lint browser clean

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

# Finds Chromium or installs it (apt as root, else Playwright's); never fails: without one the browser tests do.
browser: setup
	$(BIN)/python tests/browser.py

test: lint browser
	$(BIN)/python -m pytest $(ARGS)

test-fast: setup
	$(BIN)/python -m pytest -m "not system" $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info
