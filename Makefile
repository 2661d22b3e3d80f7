# guardrl: `make test` and `make demo` set up .venv on a fresh machine (pinned by
# constraints.txt; torch 2.13.0 CPU build) and then run.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo lint typecheck venv clean bench-nominal bench-critic

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned, so nothing can pull a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/mypy

test: $(STAMP) lint
	OMP_NUM_THREADS=2 $(BIN)/pytest -q -m "not slow"

demo: $(STAMP)
	OMP_NUM_THREADS=2 $(BIN)/guardrl demo

clean:
	rm -rf $(VENV) runs/demo
