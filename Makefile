# stipgraph: `make demo` runs the pipeline on bundled JAAD annotations; `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DATASET ?= jaad
ROOT ?= ../shared/data/jaad
OUT ?= out
MODE ?= geometry
PYTEST_ARGS ?=

.PHONY: install test demo features clean

$(BIN)/stipgraph: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.14.1 torchvision==0.29.1 || $(BIN)/pip install --quiet torch torchvision
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

install: $(BIN)/stipgraph

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: install
	$(BIN)/stipgraph demo --out $(OUT)/demo

features: install
	$(BIN)/stipgraph features --dataset $(DATASET) --root $(ROOT) --mode $(MODE) --out $(OUT)/$(DATASET)_$(MODE).h5

clean:
	rm -rf $(OUT) .pytest_cache
