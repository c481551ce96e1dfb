# The targets the README and CI call. `make test` sets everything up first.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint bench clean

$(BIN)/microforce: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(BIN)/microforce

setup: $(BIN)/microforce

demo: setup
	$(BIN)/microforce up --duration 10 --voltage step:15@0.05 -o demo.mcap --overwrite

test: setup
	$(BIN)/python -m pytest

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: setup
	for name in acquire estimator recorder replay latency reconnect visualize; do $(BIN)/microforce bench $$name; done

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .mypy_cache .ruff_cache
