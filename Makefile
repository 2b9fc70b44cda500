# Two commands for a fresh machine: `make demo` and `make test`. Each sets up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench bench-quick bench-gate bench-compare bench-readme bench-peers lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/jaxcal demo

# Two pytest workers (pytest-xdist), a test file each at a time: the suite is dominated by
# XLA compilation, which is single-threaded, so two workers use both cores of a 2-core machine.
TEST_WORKERS ?= 2

test: setup
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

# The benchmarks (benchmarks/README.md): full (~10 min) and quick (~1.5 min) runs, each target
# with PASS/MISS and the NumPy baseline of the same run beside it.
bench: setup
	$(BIN)/python benchmarks/run.py

bench-quick: setup
	$(BIN)/python benchmarks/run.py --quick

# A quick run against the committed baseline: fails when a row is 1.5x slower.
bench-gate: setup
	$(BIN)/python benchmarks/run.py --quick --gate

# Before / after side by side (REV: the revision to compare with; default where this branch
# left main), alternating the two in child processes.
bench-compare: setup
	$(BIN)/python benchmarks/compare.py $(if $(REV),--before $(REV))

# A full run that rewrites the README's performance table between its markers.
bench-readme: setup
	$(BIN)/python benchmarks/run.py --update-readme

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
