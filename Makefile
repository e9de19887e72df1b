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

# One closed-loop pivot to 45° on toothpaste (an object the bundled model never saw): the
# risk-aware and the paper's controller, each with the fused and the raw-network estimate, same seed.
demo: $(STAMP)
	rm -rf $(DEMO)/trials  # --save-trials wants a folder without trials: the last demo's are replaced
	$(BIN)/pivot control --sim --object toothpaste --goal 45 --estimator fused,lstm --policy risk-aware,paper \
		--seed 0 --plot $(DEMO)/closed_loop.png --json $(DEMO)/control.json --save-trials $(DEMO)/trials

# The whole suite, one test file per core (a file's shared fixtures are built once, in one worker).
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile

clean:
	rm -rf $(VENV) $(DEMO)
