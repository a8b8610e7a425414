# `make test` and `make demo` create .venv when it is missing and install the project into it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.open-liv-installed

.PHONY: test demo bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,sim]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest --durations=15 tests

# The most complete real thing so far: a generated LeRobot dataset, checked, trained on with the
# cpu-small recipe (held-out loss and values logged), then a tiny model fitted to a real EPIC video.
demo: $(STAMP)
	rm -rf runs/demo
	$(PY) examples/make_toy_dataset.py --out runs/demo/data --episodes 24
	$(PY) examples/make_toy_dataset.py --out runs/demo/heldout --episodes 8 --seed 1
	$(VENV)/bin/liv data check runs/demo/data
	$(VENV)/bin/liv train --preset cpu-small --data runs/demo/data --eval-data runs/demo/heldout \
		--steps 60 --batch-size 16 --eval-every 30 --log-every 20 --out runs/demo/train
	$(PY) examples/fit_one_video.py --out runs/demo/epic

bench: $(STAMP)
	$(PY) benchmarks/encode.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
