# Two entry points for a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/pip --disable-pip-version-check
export PIP_CONSTRAINT := $(CURDIR)/constraints.txt

.PHONY: demo test test-slow lint bench docs clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(PIP) install -q torch==2.13.0

$(VENV)/.installed: $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(PIP) install -q -e '.[dev]'
	touch $@

$(VENV)/.installed-docs: $(VENV)/.installed
	$(PIP) install -q -e '.[docs]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/abnet reproduce robot2d --quick --out runs/demo

test: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m "not slow"

# torch.compile / AOTInductor / two-process checks (minutes each); CI runs them too
test-slow: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m slow

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check src tests benchmarks experiments

bench: $(VENV)/.installed-dev
	$(BIN)/python benchmarks/qp.py
	$(BIN)/python benchmarks/abnet_step.py

# the documentation site (mkdocs.yml), built strictly: a broken link or docstring fails it
docs: $(VENV)/.installed-docs
	$(BIN)/mkdocs build --strict --site-dir build/site

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
