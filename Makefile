# The test command of the README: lint, format check, then the test suite on one thread, then the numeric
# tests (pytest -m numeric: the space's training and scorers, the fused decision) once more under each CPU
# kernel family torch dispatches to, so that a result that changes with the CPU's vector instructions fails
# on any machine, AVX2, AVX-512 or neither (issue 25).
VENV ?= .venv
PY := $(VENV)/bin/python
NUMERIC_KERNELS ?= avx2 default
TEST_ENV := OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1

.PHONY: test test-numeric lint format bench demo

test: lint
	$(TEST_ENV) $(PY) -m pytest tests
	$(MAKE) test-numeric

test-numeric:
	for kernel in $(NUMERIC_KERNELS); do \
		echo "numeric tests, ATEN_CPU_CAPABILITY=$$kernel"; \
		ATEN_CPU_CAPABILITY=$$kernel $(TEST_ENV) $(PY) -m pytest tests -m numeric || exit 1; \
	done

lint:
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

format:
	$(VENV)/bin/ruff format src tests benchmarks
	$(VENV)/bin/ruff check --fix src tests benchmarks
