# Two commands for a fresh machine: `make demo` and `make test`. Each sets up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench bench-quick bench-peers lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/jaxcal demo

test: setup
	$(BIN)/python -m pytest

bench: setup
	$(BIN)/python benchmarks/run.py

bench-quick: setup
	$(BIN)/python benchmarks/run.py --quick

# Optional: the peer library (pybotics) next to jaxcal, and its rows at N = 100 and 1,000
# (several minutes). --no-deps: pybotics pins numpy < 2, which jax cannot use; it runs on 2.
bench-peers: setup
	$(BIN)/python -m pip install --quiet --no-deps pybotics attrs
	$(BIN)/python benchmarks/run.py --sections peers --peer-sizes 100,1000

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
