# One entry point for a newcomer: `make serve` and `make test` (see README).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install serve test lint format soak fuzz clean

install: $(STAMP)

# Idempotent: re-runs only when the lock or the project metadata change.
$(STAMP): requirements.lock requirements-nodeps.lock pyproject.toml
	@bash scripts/system-deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps -r requirements-nodeps.lock
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

serve: install
	$(BIN)/prfusion serve --demo

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) var .pytest_cache .ruff_cache

soak: install
	$(BIN)/prfusion soak --minutes $(or $(MINUTES),10)

fuzz: install
	$(BIN)/prfusion fuzz --inputs $(or $(INPUTS),100000)
