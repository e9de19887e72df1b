# Two entry points for a fresh machine: `make demo` and `make test`.
# torch is installed first and pinned to the CPU wheel that lies on disk: an unpinned
# torch requirement would pull a multi-GB CUDA build from the registry.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TORCH  := torch==2.13.0
DEMO   := demo-output

.PHONY: demo test clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pivot simulate --objects toothpaste --protocol angle-goal --trials 1 --seed 7 --out $(DEMO)/trials --overwrite
	$(BIN)/pivot dataset info $(DEMO)/trials
	$(BIN)/pivot plot $(DEMO)/trials/00000_toothpaste_angle-goal.parquet --out $(DEMO)/trial.png

test: $(STAMP)
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) $(DEMO)
