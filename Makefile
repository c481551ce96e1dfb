# The targets the README and CI call. `make test` sets everything up first.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint bench fuzz clean

$(BIN)/microforce: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	# Compile the estimator's kernels now (numba caches them): no process or test waits for
	# a compiler later. (The offline smoother's are compiled by the warm-up's smoother run.)
	$(BIN)/python -m microforce.estimate.warmup
	$(BIN)/python -m microforce.estimate.filters
	touch $(BIN)/microforce

setup: $(BIN)/microforce

demo: setup
	$(BIN)/microforce up --duration 10 --voltage step:15@0.05 -o demo.mcap --overwrite

test: setup
	$(BIN)/python -m pytest

# The long fuzzing run: FUZZ_EXAMPLES cases per target (tests/fuzz: 7 targets, the live one
# sends that many adc payloads plus status and control messages), over 100 000 in all; the
# suite (`make test`) runs a short seeded slice of the same targets.
FUZZ_EXAMPLES ?= 15000
fuzz: setup
	MICROFORCE_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(BIN)/python -m pytest -q -p no:logging --timeout 3600 tests/fuzz --hypothesis-show-statistics

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: setup
	for name in acquire serial estimator accuracy recorder replay latency reconnect visualize; do $(BIN)/microforce bench $$name; done

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .mypy_cache .ruff_cache
