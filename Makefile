# Two commands do all set-up: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/singlelink demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy factors frontend_vo app

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m bench.factors
	$(BIN)/python -m bench.table1
	$(BIN)/python -m bench.anchor_integrity --write
	$(BIN)/python -m bench.integrity --write
	$(BIN)/python -m bench.fig10
	$(BIN)/python -m bench.plaza
	$(BIN)/python -m bench.vo
	$(BIN)/python -m bench.service
	$(BIN)/python -m bench.longdrive

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
