# gasmap — the two commands of the README:
#   make demo   build .venv if missing, then run the workflow on the embedded synthetic scene
#   make test   build .venv if missing, then run the test suite
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CORES ?= 2
PYTEST_ARGS ?=

export PATH := $(abspath $(BIN)):$(PATH)
export EGL_PLATFORM := surfaceless
export MPLBACKEND := Agg

.PHONY: venv demo test bench lint schema clean help

help:
	@echo "make demo | make test | make bench | make lint | make schema | make clean"

$(STAMP): requirements.txt requirements-nodeps.txt requirements.lock pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "gasmap needs Python 3.11 (found %d.%d): set PYTHON=/path/to/python3.11" % sys.version_info[:2])'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.txt -c requirements.lock
	$(BIN)/python -m pip install -q --no-deps -r requirements-nodeps.txt -c requirements.lock
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/snakemake --profile profiles/local --cores $(CORES)
	@echo "demo done: see results/demo/report/report.html and results/demo/floorplan/floorplan.png"

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

lint: $(STAMP)
	$(BIN)/snakemake --lint
	$(BIN)/snakemake -n --quiet

schema: $(STAMP)  ## regenerate the config schema and config.yaml from the dataclasses
	$(BIN)/python -m gasmap.config --schema > workflow/schemas/config.schema.yaml
	$(BIN)/python -m gasmap.config --yaml > config/config.yaml

clean:
	rm -rf results resources .snakemake
