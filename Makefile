# leanbake: every target works on a fresh clone that has only python3.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TSTAMP := $(VENV)/.installed-test

.PHONY: bake test bench check clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e .
	touch $@

$(TSTAMP): $(STAMP) pyproject.toml
	$(PY) -m pip install --quiet -e '.[test,report]'
	touch $@

bake: $(STAMP)
	$(PY) -m leanbake bake sample_assets/rock_height.png --height-scale 8 -o build
	$(PY) -m leanbake bake sample_assets/pebbles_normal.png -o build
	$(PY) -m leanbake bake sample_assets/water_a_height.png --height-scale 16 -o build
	$(PY) -m leanbake bake sample_assets/water_b_height.png --height-scale 5 -o build

test: $(TSTAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) -m leanbake.bench

clean:
	rm -rf build bench_out .pytest_cache .hypothesis
	find . -name __pycache__ -prune -exec rm -rf {} +
