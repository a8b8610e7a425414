# `make test` and `make demo` create .venv when it is missing and install the project into it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.open-liv-installed

.PHONY: test demo bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	bash scripts/setup_system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,sim,openvino]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest --durations=15 tests

# The main job on a CPU: MetaWorld demos -> tiny LIV trained from scratch -> rewards vs untrained
# (about 14 min on 2 cores). Run again to continue an interrupted quickstart; `rm -rf runs/quickstart`
# to start over.
demo: $(STAMP)
	$(VENV)/bin/liv quickstart --out runs/quickstart

bench: $(STAMP)
	$(PY) benchmarks/encode.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
