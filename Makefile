# Two commands do all the set-up on a fresh machine (Python >= 3.11):
#   make demo   -- the loopback demo flight (mock PX4 + obstacle publisher + daemon)
#   make test   -- lint, type check and the test suite (what CI runs)
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,bench]'
	$(BIN)/python -m mock_vehicle.kernels   # numba's cache, so that no flight waits for the compiler
	$(BIN)/python -m smpc_offboard.core.compiled
	touch $(STAMP)

# a venv with `pip install .` alone (no extras, not editable): what a user gets
BASE := .venv-base
BASE_STAMP := $(BASE)/.installed
$(BASE_STAMP): pyproject.toml $(shell find smpc_offboard mock_vehicle -name '*.py')
	rm -rf $(BASE)
	$(PY) -m venv $(BASE)
	$(BASE)/bin/pip install -q --upgrade pip
	$(BASE)/bin/pip install -q .
	cd /tmp && $(abspath $(BASE))/bin/python -m mock_vehicle.kernels
	cd /tmp && $(abspath $(BASE))/bin/python -m smpc_offboard.core.compiled
	touch $(BASE_STAMP)

.PHONY: install demo test bench long base-check results
install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m tools.demo $(ARGS)

test: $(STAMP)
	$(BIN)/ruff check smpc_offboard mock_vehicle tools tests
	$(BIN)/mypy smpc_offboard mock_vehicle tools
	$(BIN)/python -m pytest -m "not long" -n auto --dist loadgroup $(ARGS)
	$(MAKE) base-check

base-check: $(BASE_STAMP)
	$(BASE)/bin/python tools/base_check.py

long: $(STAMP)
	$(BIN)/python -m pytest -m long $(ARGS)

bench: $(STAMP)
	$(BIN)/python -m tools.bench_solver

# the tables and charts of docs/results.md, from the recorded sweeps (docs/results/*.jsonl;
# the retired ones are in docs/results/history/, which tools.experiments does not read)
EXPERIMENTS := environments covariance-sweep tolerance-sweep tolerance-sweep-fixed chance-validity linearization \
	tracker-covariance crossing risk-time risk-headline model random-worlds random-worlds-parts tuning-worlds
results: $(STAMP)
	@for e in $(EXPERIMENTS); do \
		if [ -f docs/results/$$e.jsonl ]; then \
			$(BIN)/python -m tools.experiments $$e --out docs/results --markdown --plot docs/results/$$e.png \
				> docs/results/$$e.md && echo "docs/results/$$e.md, .png"; \
		fi; \
	done
	$(BIN)/python -m tools.results_doc docs/results.md
