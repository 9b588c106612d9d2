# Two commands for a fresh machine: `make run` and `make test`.
# Each creates the virtual environment in .venv and installs what it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean system-deps warm

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/python -m hybridfluid.viewer.warmup dam_break
	touch $(STAMP)

# Numba's cache for every solver (the tests use them all); the install stamp above warms
# dam_break's (what `make run` shows), so that the viewer's first start does not compile.
warm: $(STAMP)
	$(BIN)/python -m hybridfluid.viewer.warmup --all

# The main job: the live viewer on the default scene (prints the URL and opens the browser).
run: $(STAMP)
	$(BIN)/hybridfluid view

# System packages for the tests (Debian's chromium for the viewer's browser tests).
system-deps:
	bash scripts/install-system-deps.sh

# Every test of the default suite, after the linter.
test: $(STAMP) system-deps warm
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/hybridfluid bench

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
