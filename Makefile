# Two commands do all set-up: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

# The editable install is a tree of links to the source files (so that mypy and every tool see
# the installed `singlelink.*` names): a module added or removed needs it rebuilt, hence the
# package folders as prerequisites.
PACKAGES := $(shell find app factors frontend_vo -name __init__.py -exec dirname {} \;)

$(STAMP): pyproject.toml $(PACKAGES)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]' --config-settings editable_mode=strict
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/singlelink demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy -p singlelink.factors -p singlelink.frontend_vo -p singlelink.app

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m bench.factors --write
	$(BIN)/python -m bench.table1 --write
	$(BIN)/python -m bench.anchor_integrity --write
	$(BIN)/python -m bench.integrity --write
	$(BIN)/python -m bench.fig10 --write
	$(BIN)/python -m bench.plaza --write
	$(BIN)/python -m bench.vo --write
	$(BIN)/python -m bench.service --write
	$(BIN)/python -m bench.longdrive --write

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
