# The README's two commands: `make demo` and `make test`. Both create .venv and install the project.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/propvent: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

install: $(BIN)/propvent

demo: install
	$(BIN)/propvent demo

test: install
	$(BIN)/python -m pytest

.PHONY: install demo test
