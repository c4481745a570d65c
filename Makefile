# Set-up is idempotent: .venv is created if missing, and the project is (re)installed only when
# pyproject.toml changed since the last install.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.deconf-installed

.PHONY: demo test test-long bench experiment notebooks smoke clean install docs

install: $(STAMP)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[il,dev,docs]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/deconf demo

# the suite runs on TEST_JOBS processes (pytest-xdist), one test file per process at a time (module fixtures are
# built once); TEST_JOBS=0 runs it in this process
TEST_JOBS ?= 2
test: $(STAMP)
	$(BIN)/pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder --durations=25 -m "not long"

test-long: $(STAMP)
	$(BIN)/pytest -q -n $(TEST_JOBS) --dist loadfile -m long

bench: $(STAMP)
	env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE $(BIN)/python benchmarks/run.py

experiment: $(STAMP)
	$(BIN)/deconf experiment --tables 1,2,3,4,5 --seeds 10 --max-seeds 20 --profile paper --out results/v2

# the documentation site, strict (warnings are errors), into docs/_build/html; open docs/_build/html/index.html
docs: $(STAMP)
	$(BIN)/python -m sphinx -W --keep-going -b html docs docs/_build/html

notebooks: $(STAMP)
	$(BIN)/python notebooks/execute.py

clean:
	rm -rf $(VENV) build *.egg-info
