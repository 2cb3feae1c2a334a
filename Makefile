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
	touch $(STAMP)

.PHONY: install demo test bench long
install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m tools.demo $(ARGS)

test: $(STAMP)
	$(BIN)/ruff check smpc_offboard mock_vehicle tools tests
	$(BIN)/mypy smpc_offboard mock_vehicle
	$(BIN)/python -m pytest -m "not long" $(ARGS)

long: $(STAMP)
	$(BIN)/python -m pytest -m long $(ARGS)

bench: $(STAMP)
	$(BIN)/python -m tools.bench_solver
