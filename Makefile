# Set-up is implicit: every target creates (or reuses) the local virtual environment .venv,
# with torch 2.13.0 (CPU) and koopoc installed editable with its learn, test, gym and docs extras. Re-installs when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.koopoc-installed

.PHONY: setup run test test-fast docs bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[learn,test,gym,docs]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/koopoc run dubins

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)     # the inner loop: everything but the end-to-end runs marked slow
	$(BIN)/python -m pytest -q -m "not slow"

docs: $(STAMP)     # the Sphinx documentation in docs/_build/html; any warning fails the build
	$(BIN)/python -m sphinx -E -W --keep-going -q -b html docs docs/_build/html

bench: $(STAMP)
	$(BIN)/python benchmarks/nmpc.py

clean:
	rm -rf $(VENV) runs .pytest_cache docs/_build
