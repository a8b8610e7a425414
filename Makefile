# `make test` and `make demo` create .venv when it is missing and install the project into it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.open-liv-installed

.PHONY: test test-avx2 demo bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	bash scripts/setup_system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,sim,openvino,rl,ray]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m ruff check src tests benchmarks
	$(PY) -m mypy
	$(PY) -m pytest --durations=15 tests benchmarks/tests

# The numerics tests on the AVX2 kernels (fp32 only, no native bf16), run on a CPU that has more by
# capping ATen's and oneDNN's kernels; on an AVX2-only CPU `make test` already ran them so.
NUMERICS_TESTS := tests/test_backends.py tests/test_model.py tests/test_objectives.py tests/test_reward.py
test-avx2: $(STAMP)
	@if [ "$$($(PY) -c 'from open_liv.model import cpu_isa; print(cpu_isa())')" = AVX2 ]; then \
	    echo "test-avx2: this CPU is AVX2 already; make test ran these kernels"; \
	else \
	    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 $(PY) -m pytest -q $(NUMERICS_TESTS); \
	fi

# The main job on a CPU: MetaWorld demos -> tiny LIV trained from scratch -> rewards vs untrained
# (about 14 min on 2 cores). Run again to continue an interrupted quickstart; `rm -rf runs/quickstart`
# to start over.
demo: $(STAMP)
	$(VENV)/bin/liv quickstart --out runs/quickstart

bench: $(STAMP)
	$(PY) benchmarks/encode.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
