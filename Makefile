# Quick start: `make run` (the main job) and `make test` (the whole suite).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-run
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test lint clean

# the main job needs the runtime dependencies only; the suite also its test tools
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(STAMP)

$(TEST_STAMP): pyproject.toml $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,bench,plot,test,fleet]'
	touch $(TEST_STAMP)

run: $(STAMP)
	$(BIN)/posd run --duration 15 --out logs

lint: $(TEST_STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy fusion hal daq services bench

test: $(TEST_STAMP) lint
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) logs .mypy_cache .ruff_cache .pytest_cache
