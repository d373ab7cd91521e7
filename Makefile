# dtpipe: `make demo` sets up and runs the example; `make test` sets up and runs the tests.
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.dtpipe-setup

.PHONY: setup demo test test-all bench docs clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

demo: setup
	$(BIN)/dtpipe run examples/workshop.yaml

test: setup
	$(BIN)/python -m pytest -q

test-all: setup
	$(BIN)/python -m pytest -q -m "slow or not slow"

bench: setup
	$(BIN)/python benchmarks/engine.py

docs: setup
	$(BIN)/dtpipe stages --markdown > docs/pipeline-reference.md

clean:
	rm -rf examples/out .pytest_cache
