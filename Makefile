# The test command of the README: lint, format check, then the test suite on one thread.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: test lint format bench demo

test: lint
	OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 $(PY) -m pytest tests

lint:
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

format:
	$(VENV)/bin/ruff format src tests benchmarks
	$(VENV)/bin/ruff check --fix src tests benchmarks
