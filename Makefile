# Set-up is implicit: every target creates (or reuses) the local virtual environment .venv,
# with torch 2.13.0 (CPU) and koopoc installed editable with its learn, test and gym extras. Re-installs when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.koopoc-installed

.PHONY: setup run test test-fast bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[learn,test,gym]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/koopoc run dubins

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)     # the inner loop: everything but the end-to-end runs marked slow
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/python benchmarks/nmpc.py

clean:
	rm -rf $(VENV) runs .pytest_cache
