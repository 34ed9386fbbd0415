VENV  := .venv
STAMP := $(VENV)/.installed
PY    := $(VENV)/bin/python

.PHONY: demo test test-fast lint setup bench docs

$(STAMP): pyproject.toml scripts/setup.sh web/package-lock.json
	bash scripts/setup.sh

setup: $(STAMP)

## Run the whole pipeline on the built-in demo scene (creates it on first use).
demo: $(STAMP)
	$(VENV)/bin/giga-orchestrate demo

## Run the test suite (what CI runs).
test: $(STAMP)
	$(PY) -m pytest -q tests

## The suite without the end-to-end and Ray tests (marked slow): a few minutes.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests

## ruff: lint and formatting.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

## Regenerate docs/configuration.md from the config schema.
docs: $(STAMP)
	$(PY) scripts/config_docs.py

## The quick benchmarks (under 15 minutes on 2 cores); each prints one JSON line per case.
## The long ones (demo ablation, survey scale, real photos, GPU) are in docs/benchmarks.md.
bench: $(STAMP)
	$(PY) -m bench.render_cpu
	$(PY) -m bench.plan_scale
	$(PY) -m bench.plan_coverage
	$(PY) -m bench.tsdf_budget
