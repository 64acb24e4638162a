# `make test` and `make demo` are the whole set-up on a fresh machine: each creates .venv if
# missing and installs the pinned requirements into it first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Keep TensorFlow quiet and on the CPU; it only reads RLDS here.
export TF_CPP_MIN_LOG_LEVEL := 2
# Some machines (this one) set it; the venv is installed without .pyc files, so without this every
# process, each test's CLI subprocess included, would compile what it imports from source again.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: test demo venv bench-data gpu-wheels clean

venv: $(STAMP)

# No byte-compiling at install: pip's (on one core) was 150 of its 227 s here, and compiling the whole
# venv with compileall -j 0 took 40-82 s for 20,579 files, of which the suite imports 7,937. Python
# writes each module's .pyc when it is first imported instead (see `unexport` above).
$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip==26.3
	$(PY) -m pip install --quiet --no-compile -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# Two workers, one test file each at a time (module fixtures built once; tests/conftest.py keeps the
# MJX files together in one worker and hands out the longest first): CI has 2 cores, and most of a
# test's time is one single-threaded XLA compile.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup tests

demo: $(STAMP)
	$(PY) -m experiments.demo

bench-data: $(STAMP)
	$(PY) experiments/bench_data.py

# What the GPU machine (Python 3.12, JAX/flax/optax/orbax/torch already there) lacks, as wheels in
# .whl/ at the versions requirements.txt pins, for the device calls in BENCHMARKS.md to carry.
GPU_WHEELS := tqdm mujoco mujoco-core mujoco-studio mujoco-mjx glfw PyOpenGL trimesh grain array_record portpicker treescope
GPU_PLATFORMS := $(foreach n,28 27 17,--platform manylinux_2_$(n)_x86_64) --platform manylinux2014_x86_64 \
	--platform manylinux1_x86_64 --platform any
gpu-wheels:
	mkdir -p .whl
	for name in $(GPU_WHEELS); do \
	  spec=$$(grep -i -E "^$$name==" requirements.txt) || { echo "$$name is not pinned in requirements.txt"; exit 2; }; \
	  $(PYTHON) -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
	    $(GPU_PLATFORMS) -d .whl "$$spec" || exit 1; \
	done
	du -sh .whl

clean:
	rm -rf $(VENV) .pytest_cache
