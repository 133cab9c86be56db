# Two commands on a fresh machine: `make demo` (the main job, CPU) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -U pip
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

DEMO_STAMP := $(shell date +%Y%m%d-%H%M%S)
DEMO_DIR ?= runs/demo-$(DEMO_STAMP)

# reacher1d with EvoControl (mlp) and two baselines at budget=small on the CPU, then the normalized-score table
demo: $(STAMP)
	$(BIN)/evoctl train -m env=reacher1d lowlevel=mlp,pd,torque budget=small hydra.sweep.dir=$(DEMO_DIR)
	$(BIN)/evoctl eval runs=$(DEMO_DIR) episodes=64 out=$(DEMO_DIR)/eval

# Two pytest workers, a test file each at a time (module-level caches and fixtures stay in one process): the
# suite is mostly single-threaded XLA compilation, so two workers on two cores take about half the time. The
# files go out in the order tests/conftest.py gives them, the heaviest first (not re-sorted by test count).
TEST_WORKERS ?= 2
test: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

lint: $(STAMP)
	$(BIN)/ruff check src tests scripts
	$(BIN)/ruff format --check src tests scripts

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
