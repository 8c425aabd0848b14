# The two README commands, `make demo` and `make test`, each create or reuse .venv and
# install the project into it with pip, pinned by constraints.txt.
PYTHON ?= python3.11
VENV ?= .venv
PIP_ARGS ?=
# the extras installed: CI adds ray (`EXTRAS=test,ray`) so that the --engine ray tests run there too
EXTRAS ?= test
BIN := $(VENV)/bin
comma := ,
# one stamp per set of extras: `make install EXTRAS=test,ray` after a plain `make install` installs ray
STAMP := $(VENV)/.fmae-installed-$(subst $(comma),-,$(EXTRAS))
FMAE_SHARED_DATA ?= $(abspath ../shared/data)
export FMAE_SHARED_DATA

.PHONY: demo test test-fast lint wheel-check bench clean install

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=python3"; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt $(PIP_ARGS) -e '.[$(EXTRAS)]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m fmae_eval.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=20

# The tests not marked slow, on every core (pytest-xdist): the loop while working on something.
# One OpenMP thread per worker: the workers already fill the cores, and torch's default (a thread
# per core in every worker) oversubscribes them; its threads spin waiting for each other
# (tests/models/test_paper_semantics.py on a loaded 2-core machine: 43 s of CPU, 5.6 s with 1 thread).
test-fast: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not slow" -n auto --durations=10

# ruff (pyflakes, import order, bugbear, docstrings), mypy (the typed packages listed in
# pyproject.toml) and the import contract (the layers of docs/ARCHITECTURE.md): all three run,
# and lint fails if any of them failed.
lint: $(STAMP)
	@status=0; \
	echo "== ruff"; $(BIN)/ruff check fmae_eval trainers tests bench || status=1; \
	echo "== mypy"; $(BIN)/mypy || status=1; \
	echo "== import contract"; $(BIN)/lint-imports || status=1; \
	exit $$status

# Builds the wheel and runs it from a fresh virtual environment outside the repository (CI runs it too).
wheel-check:
	.ci/wheel-check $(PYTHON)

bench: $(STAMP)
	$(BIN)/python bench/ingest_bench.py

clean:
	rm -rf $(VENV) build *.egg-info
