#!/usr/bin/env bash
# One call of the pending GPU run (BENCHMARKS.md, "Performance suite against the PyTorch stack"), as
# the device machine runs it: installs the wheels carried in .whl/ (`make gpu-wheels`), runs the suite
# with the arguments given, and packs every experiments/results/suite_* folder into $OUT/suite.tgz
# (a call brings back at most 8 files; unpack it into experiments/results/ before the next call).
#
#   bash experiments/device_call.sh --out experiments/results/suite_gpu --only train --budget 540
set -u
cd "$(dirname "$0")/.." || exit 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site1 .whl/*.whl || {
    echo "device_call: installing .whl/ failed (run 'make gpu-wheels' here and carry .whl)" >&2; exit 2; }
export PYTHONPATH="/tmp/site1:$PWD" PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader || true
python3 experiments/bench_suite.py "$@"
rc=$?
folders=$(cd experiments/results && ls -d suite_* 2>/dev/null)
[ -n "$folders" ] && tar czf "${OUT:-/tmp}/suite.tgz" -C experiments/results $folders
exit $rc
