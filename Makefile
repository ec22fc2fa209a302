# The two commands of the README. Each creates .venv when it is missing and installs into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU build of torch 2.13.0 lies on disk here; asking for it by version keeps pip offline.
TORCH := torch==2.13.0

.PHONY: test reproduce quick lint clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH) || $(BIN)/pip install --quiet 'torch>=2.13,<2.15'

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@ $(VENV)/.installed

## make test: install with the dev extras and run every test (the notebook included).
test: $(VENV)/.installed-dev
	$(BIN)/python -m trainers.fused  # compile the fused engine once, before the workers start
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

## make reproduce: the paper's experiments -> results/ (figures and REPORT.md).
reproduce: $(VENV)/.installed
	$(BIN)/kshare reproduce --out results

## make quick: a few runs of every case, to see the whole pipeline in minutes.
quick: $(VENV)/.installed
	$(BIN)/kshare reproduce --quick --out results-quick

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean-venv:
	rm -rf $(VENV)
