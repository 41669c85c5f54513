# Two entry points: `make run` (the default experiment) and `make test` (lint + tests).
# Both create the virtual environment on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The tests run on one pytest-xdist worker per core (at most 8), one torch thread each
# (tests/conftest.py); worksteal evens out the long integration tests.
PARALLEL := -n auto --maxprocesses 8 --dist worksteal

.PHONY: run test test-slow lint format bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/tacrl compare --benchmark quadratic --methods 3rl,er,finetuning --tasks 3 --dims 8 \
		--steps 6000 --eval-every 500 --seeds 0,1,2 --out runs/make-run --overwrite
	$(BIN)/tacrl report runs/make-run --out runs/make-run/report

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

test: lint
	$(BIN)/pytest -q $(PARALLEL)

test-slow: $(STAMP)
	$(BIN)/pytest -q -m slow $(PARALLEL)

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks
	$(BIN)/ruff check --fix src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/throughput.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
