# Two entry points (README Quickstart): `make train` and `make test`.
# Each builds .venv from requirements.lock on first use; only python3 (3.11) and pip are needed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/paper
SEED   ?= 0

.PHONY: venv train smoke test bench clean

venv: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

train: $(STAMP)
	$(BIN)/python -m dpdjax.train --preset paper --seed $(SEED) --out $(OUT)

smoke: $(STAMP)
	$(BIN)/python -m dpdjax.train --preset smoke --seed $(SEED) --out runs/smoke

test: $(STAMP)
	$(BIN)/python tests/run_suite.py tests

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run

clean:
	rm -rf $(VENV) .pytest_cache
