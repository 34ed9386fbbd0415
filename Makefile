VENV  := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test setup bench

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: $(STAMP)

## Run the whole pipeline on the built-in demo scene (creates it on first use).
demo: $(STAMP)
	$(VENV)/bin/giga-orchestrate demo

## Run the test suite.
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q tests

bench: $(STAMP)
	for b in bench/*.py; do $(VENV)/bin/python $$b; done
