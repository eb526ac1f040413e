# Set-up and the two everyday jobs. `make demo` and `make test` work on a fresh
# machine: they create the virtual environment and install the project first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo demo-quick test test-fast lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/gtauav demo --out demo-run

demo-quick: $(STAMP)
	$(BIN)/gtauav demo --out demo-run --quick

test: $(STAMP)
	$(BIN)/ruff check gtauav_build tests benchmarks examples
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check gtauav_build tests benchmarks examples

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_tile.py

clean:
	rm -rf demo-run .pytest_cache
