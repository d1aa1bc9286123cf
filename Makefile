# skillbus: the two commands of the README.
#   make demo   learn the paper's via-point task (Sect. 5.1) on a realistic UR5, on this machine
#   make test   run the test suite (make test-fast: without the slow tests; make lint)
# Both create .venv and install everything on first use.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test test-fast lint install bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "skillbus needs Python >= 3.11, found " + sys.version.split()[0]'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# The benchmarks' extras (matplotlib, Ray as a reference) only for `make bench`: the
# tests need neither, and CI installs what `make test` needs.
$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	@touch $(BENCH_STAMP)

install: $(STAMP)

# On the realistic UR5 CB3 profile (servoj lag, payload, friction, protective stops): the
# one-shot conditioning misses the via-point; ILC, learning from what the arm executed,
# closes the gap in a few roll-outs. Then ILC over an ensemble of arms (servo lag +-3 ms,
# a payload of 0-2 kg set to within 0.2 kg), and every skill on held-out arms: the nominal
# skill misses the tolerance there, the ensemble's holds. The summary at the end shows them all.
demo: $(STAMP)
	$(BIN)/skillbus check tasks/paper_5_1.toml --profile ur5-cb3
	SKILLBUS_SIMULATE_DEMOS=1 SKILLBUS_ALGORITHMS="conditioning ilc bayes-pi2" \
	  SKILLBUS_ROBUST=tasks/paper_5_1_robust.toml \
	  deploy/local/up.sh tasks/paper_5_1.toml --profile ur5-cb3 --seed 0 --updates 20

# Two test processes (pytest-xdist), each taking whole files (module fixtures, the fixed
# ports of the viewer tests): most tests wait on services they started, so on 2 cores
# this halves the time (1242 s -> 707 s measured). Files go out longest first
# (tests/conftest.py, FILE_SECONDS; --no-loadscope-reorder keeps that order).
# TEST_JOBS=1 runs them one by one.
TEST_JOBS ?= 2
XDIST = -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder

test: lint
	$(BIN)/python -m pytest -q $(XDIST) --durations=15

# The inner loop: everything but the tests marked slow (whole learning runs, several
# processes), and a tenth of each fuzz test's examples; make test runs them all and is
# what CI runs.
test-fast: lint
	SKILLBUS_FUZZ_SCALE=0.1 $(BIN)/python -m pytest -q $(XDIST) -m "not slow" --durations=10

lint: $(STAMP)
	$(BIN)/ruff check shared services tests benchmarks
	$(BIN)/typos shared services tests benchmarks docs deploy README.md tasks
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(BENCH_STAMP)
	$(BIN)/python benchmarks/rollout_speed.py
	$(BIN)/python benchmarks/learning.py

clean:
	rm -rf $(VENV) runs benchmarks/results .pytest_cache
