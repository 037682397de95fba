# Two commands from a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean benchmark

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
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
