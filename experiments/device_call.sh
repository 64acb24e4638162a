#!/usr/bin/env bash
# One call of the pending GPU run (BENCHMARKS.md, "Performance suite against the PyTorch stack"), as
# the device machine runs it: installs the wheels carried in .whl/ (`make gpu-wheels`), runs the suite
# with the arguments given, and packs its --out folder into $OUT/suite.tgz after every benchmark and
# every 30 s while one runs (a call brings back at most 8 files, and one cut off by its time limit
# still brings back what was done; unpack it into experiments/results/ before the next call).
#
#   bash experiments/device_call.sh --out experiments/results/suite_gpu --only train --budget 540
set -u
started=$(date +%s)  # --budget counts from here: the installs below are part of the call
cd "$(dirname "$0")/.." || exit 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site1 .whl/*.whl || {
    echo "device_call: installing .whl/ failed (run 'make gpu-wheels' here and carry .whl)" >&2; exit 2; }
export PYTHONPATH="/tmp/site1:$PWD" PYTHONUNBUFFERED=1
# JAX takes 75% of the card unless told otherwise: the 7B training rows need more (about 61 GB
# predicted for the grouped LoRA step), and one process at a time holds the GPU. jaxlib refuses
# this name beside its older one, so a caller's own setting of either stands.
if [ -z "${XLA_PYTHON_CLIENT_MEM_FRACTION:-}" ] && [ -z "${XLA_CLIENT_MEM_FRACTION:-}" ]; then
    export XLA_CLIENT_MEM_FRACTION=0.95
fi
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader || true
exec python3 experiments/bench_suite.py "$@" --since "$started" --pack "${OUT:-/tmp}/suite.tgz"
