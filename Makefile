# leanbake: every target works on a fresh clone that has only python3.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: bake test bench check stability clean

# One install step for every target (package + test, report and dask extras), so
# `make -j` never runs two pip installs into the same venv at once.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,report,gpu,dask]'
	# The third-party KTX2 reader the tests cross-check against (npm ktx-parse).
	if command -v npm >/dev/null; then npm install --silent --no-audit --no-fund --prefix $(VENV)/npm ktx-parse@2.0.0; fi
	touch $@

# Incremental: a second `make bake` rebuilds nothing and says so.
bake: $(STAMP)
	$(PY) -m leanbake build sample_assets/scene.toml -o build

# Depends on bake, so `make -j bake check` never checks a half-built build/.
check: bake
	$(PY) -m leanbake check build --scene sample_assets/scene.toml

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) tools/bench.py
	$(PY) tools/bench_scene.py

# The precision table of docs/numerics.md.
stability: $(STAMP)
	$(PY) tools/stability_table.py
	$(PY) tools/texel_precision_table.py

clean:
	rm -rf build bench_out .pytest_cache .hypothesis
	find . -name __pycache__ -prune -exec rm -rf {} +
