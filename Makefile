# Two commands from a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# CONSTRAINTS=constraints.txt installs the exact versions VISTA was tested with (Python 3.11);
# left empty, pip takes the newest versions pyproject.toml's bounds allow
CONSTRAINTS ?=

.PHONY: demo test install clean benchmark

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(if $(CONSTRAINTS),-c $(CONSTRAINTS)) -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/vista demo

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

benchmark: $(STAMP)
	$(BIN)/python benchmarks/simulate_fps.py

clean:
	rm -rf $(VENV) .pytest_cache
