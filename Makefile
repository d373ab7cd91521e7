# dtpipe: `make demo` sets up and runs the example; `make test` sets up and runs the tests.
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.dtpipe-setup

# The example workshop: 5 procedural machines in a 10 x 7 m room, 4 TLS stations at 0.6 degrees.
EXAMPLE_SCENE := --seed 7 --stations 4 --objects 5 --room 10x7 --resolution 0.6

.PHONY: setup demo test quick test-quick bench docs weights classes clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh dtpipe/viewer/viewer.js
	VENV=$(VENV) bash scripts/setup.sh

examples/scans/truth.json: | $(STAMP)
	$(BIN)/dtpipe synth scene examples/scans $(EXAMPLE_SCENE) --force

demo: setup examples/scans/truth.json
	$(BIN)/dtpipe run examples/workshop.yaml
	$(BIN)/dtpipe eval run examples/out --truth examples/scans/truth.json

# Every test, the slow ones included (CI runs this). quick, between commits: those not marked slow,
# on two processes, each test file on one of them (its module fixtures built once); under 3 minutes
# on 2 cores.
test: setup
	$(BIN)/python -m pytest -q -m "slow or not slow"

quick: setup
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

test-quick: quick

bench: setup
	$(BIN)/python benchmarks/engine.py
	$(BIN)/python benchmarks/synth.py
	$(BIN)/python benchmarks/completion.py
	$(BIN)/python benchmarks/batch.py

# The completion model shipped in dtpipe/completion/weights/ (needs ../shared/data/meshes; < 2 h on 2 cores).
weights: setup
	bash scripts/train_shipped.sh

# The equipment classifier shipped in stages/classes.json (procedural views only; ~6 min on 2 cores).
classes: setup
	bash scripts/train_classes.sh

docs: setup
	$(BIN)/dtpipe stages --markdown > docs/pipeline-reference.md

clean:
	rm -rf examples/out examples/scans .pytest_cache
