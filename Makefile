# Quick start: `make demo` and `make test`. Both set up .venv first when it is missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# the data beside the checkout, when it is there; override with STACKLSH_DATA=...
export STACKLSH_DATA ?= $(abspath ../shared/data)

.PHONY: demo test test-each test-system lint eval bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/stacklsh demo

# what the tests need beyond Python: Debian's Prometheus and Chromium, installed when missing
test-system:
	tests/system-packages.sh

# ruff's rules of pyproject.toml ([tool.ruff]) over the tree; `ruff check --fix .` mends the import order
lint: $(STAMP)
	$(BIN)/ruff check .

# the tests' random order (pytest-randomly): a fresh seed every run, printed; SEED=N replays one
ifndef SEED
SEED := $(shell od -An -N4 -tu4 /dev/urandom | tr -d ' ')
endif

# two workers (one per core here), a test file each at a time: a file's fleet stays in one worker
test: $(STAMP) test-system lint
	@echo "tests in a random order: seed $(SEED) (make test SEED=$(SEED) runs them in the same order)"
	$(BIN)/python -m pytest -q -n auto --dist loadfile --randomly-seed=$(SEED)

# every test file alone, in a pytest process of its own: which files fail alone
test-each: $(STAMP) test-system
	PYTHON=$(BIN)/python tests/each-file.sh

eval: $(STAMP)
	$(BIN)/stacklsh eval oakland --data $(STACKLSH_DATA)/oakland3d --out report.json --plots plots

bench: $(STAMP)
	$(BIN)/python -m bench.bench_inference --data $(STACKLSH_DATA)/oakland3d --out bench.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
