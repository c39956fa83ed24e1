# The two commands a newcomer needs: `make run` and `make test`. Both create the virtual
# environment on first use; nothing outside this folder is installed.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test lint typecheck pytest preview bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required (set PYTHON=...)")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

## Start the system: router, replay, learner and 2 actors under supervisord (Ctrl-C stops it).
run: $(STAMP)
	$(BIN)/tfd up

## Render the world preview sheet.
preview: $(STAMP)
	$(BIN)/tfd preview --out runs/preview.png

## Everything CI checks: lint, format, strict typing, the test suite.
test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/pytest

bench: $(STAMP)
	$(BIN)/tfd bench env

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
