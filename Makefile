# robomill: `make demo` and `make test` set everything up on a fresh Debian machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: setup setup-test demo test lint bench clean

setup:
	@PYTHON=$(PYTHON) bash tools/setup.sh $(VENV)

# The tests also drive a real browser (tests/test_browser.py): Debian's chromium.
setup-test:
	@PYTHON=$(PYTHON) bash tools/setup.sh $(VENV) --browser

demo: setup
	$(BIN)/robomill demo -o $(OUT)

# The suite runs in TEST_WORKERS processes (pytest-xdist, one test file per worker so a
# file's fixtures are built once); TEST_WORKERS=0 runs it in this process. Each worker
# computes with TEST_THREADS BLAS threads: one worker per core with a thread per core
# each oversubscribed the cores.
TEST_WORKERS ?= auto
TEST_THREADS ?= 1

test: setup-test
	$(BIN)/ruff check .
	OMP_NUM_THREADS=$(TEST_THREADS) OPENBLAS_NUM_THREADS=$(TEST_THREADS) \
	  $(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: setup-test
	$(BIN)/python -m tests.benchmarks.distance --update-readme
	$(BIN)/python -m tests.benchmarks.toolpath --update-readme
	$(BIN)/python -m tests.benchmarks.ik --update-readme
	$(BIN)/python -m tests.benchmarks.cutsim --update-readme
	$(BIN)/python -m tests.benchmarks.alignment --update-readme
	$(BIN)/python -m tests.benchmarks.decompose --update-readme
	$(BIN)/python -m tests.benchmarks.compensate --update-readme
	$(BIN)/python -m tests.benchmarks.dynamics --update-readme
	$(BIN)/python -m tests.benchmarks.ilc --update-readme
	$(BIN)/python -m tests.benchmarks.ident --update-readme
	$(BIN)/python -m tests.benchmarks.ui --update-readme
	$(BIN)/python -m tests.benchmarks.diagnose --update-readme

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(OUT) .pytest_cache build *.egg-info
