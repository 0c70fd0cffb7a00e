# visform: two commands on a fresh machine.
#   make demo   - the paper's Fig. 5 scenario into runs/paper_fig5/, printing where the figures are
#   make test   - the test suite (default: fast suite; `make test-slow` adds the long property tests)
#   make bench  - benchmarks (medians and ratios against a baseline in the same process)
PYTHON ?= python3
VENV ?= .venv
BIN = $(VENV)/bin
STAMP = $(VENV)/.installed

.PHONY: demo test test-slow bench install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/visform run scenarios/paper_fig5.toml --out runs/paper_fig5

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
