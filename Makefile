# stipgraph: `make demo` runs the pipeline on bundled JAAD annotations; `make test` runs the tests,
# `make test-fast` all but the slow ones (both on TEST_WORKERS processes), `make lint` ruff over the code,
# tests and benchmarks.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DATASET ?= jaad
ROOT ?=
OUT ?= out
MODE ?= geometry
PYTEST_ARGS ?=
# Test files run on this many processes side by side (pytest-xdist; one file's tests stay on one process).
TEST_WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

.PHONY: install lint test test-fast demo features results bench clean

$(BIN)/stipgraph: pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.14.1 torchvision==0.29.1 || $(BIN)/pip install --quiet torch torchvision
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

install: $(BIN)/stipgraph

lint: install
	$(BIN)/ruff check stipgraph tests benchmarks

test: install
	$(PYTEST) $(PYTEST_ARGS)

# The suite without the tests marked slow (end-to-end runs, the fuzz campaign, the benchmarks' own tests).
test-fast: install
	$(PYTEST) -m "not slow" $(PYTEST_ARGS)

demo: install
	$(BIN)/stipgraph demo --out $(OUT)/demo

# With ROOT=DIR, reads that dataset; without it, the bundled JAAD annotations (jaad) or a small
# synthetic dataset in the real format (stip, pie), which the first line printed says.
features: install
	@$(BIN)/stipgraph features --dataset $(DATASET) $(if $(ROOT),--root $(ROOT),--sample) --mode $(MODE) \
		--out $(OUT)/$(DATASET)_$(MODE).h5

# Cross-validation of every model under every protocol -> docs/results.md, docs/figures/, README table.
# Resumable: rerun after an interruption.
results: install
	$(BIN)/python benchmarks/results.py --out $(OUT)/results --docs docs --readme README.md --jobs 2

# The throughput benchmarks, each printing one JSON object (also kept in $(OUT)/bench/): streaming
# (benchmarks/stream.py), one training epoch cached vs end to end, eval throughput on cached features.
BENCHMARKS ?= stream train eval
bench: install
	@mkdir -p $(OUT)/bench
	@set -e; for name in $(BENCHMARKS); do \
		echo "benchmarks/$$name.py" >&2; \
		$(BIN)/python benchmarks/$$name.py > $(OUT)/bench/$$name.json; cat $(OUT)/bench/$$name.json; \
	done

clean:
	rm -rf $(OUT) .pytest_cache
