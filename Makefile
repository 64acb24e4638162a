# `make test` and `make demo` are the whole set-up on a fresh machine: each creates .venv if
# missing and installs the pinned requirements into it first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Keep TensorFlow quiet and on the CPU; it only reads RLDS here.
export TF_CPP_MIN_LOG_LEVEL := 2

.PHONY: test demo venv bench-data clean

venv: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip==26.3
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(PY) -m experiments.demo

bench-data: $(STAMP)
	$(PY) experiments/bench_data.py

clean:
	rm -rf $(VENV) .pytest_cache
