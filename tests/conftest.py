"""Shared test set-up. Sharding tests need 8 simulated CPU devices; that must be set before jax loads."""

import atexit
import os
import shutil
import tempfile

# LLVM at -O0: the suite's programs are tiny and run in milliseconds, but compiling them is most of
# its time, and -O0 cuts a verifier step's compile by 40% and an MJX step's by 25% (jaxlib 0.10.2, this
# CPU). It changes machine code, not the HLO programs or their semantics; the CLI subprocesses that
# tests start inherit it.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
# One fresh persistent compilation cache per test session, shared with the CLI subprocesses some tests
# start: MJX programs compile for minutes on a CPU, and the same ones recur across tests. The process
# that made it removes it at exit (up to 20 MB a run, which piled up in /tmp); xdist workers inherit it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="rmjax-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
# Every program, not only those over JAX's 1 s default: the CLI subprocesses the train, prefs and
# report tests start each compile the same small programs again (test_train: 203 s -> 172 s here).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402

BRIDGE_DEBUG = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "bridge_debug",
                            "bridge_dataset", "1.0.0")


@pytest.fixture(scope="session")
def bridge_debug_dir() -> str:
    """The real Bridge V2 debug episodes beside the checkout; tests that need them skip without."""
    path = os.path.abspath(BRIDGE_DEBUG)
    if not os.path.isfile(os.path.join(path, "dataset_info.json")):
        pytest.skip(f"real Bridge V2 debug set not found at {path} (it lives in ../shared/data/bridge_debug)")
    return path


# `make test` runs `pytest -n 2 --dist loadgroup`: each module is one unit of work (its module
# fixtures built once), except the modules that compile MJX physics, which share one unit and so one
# worker process, where `make_env` and `Env.jit` keep the compiled reset and step (the step is about a
# minute of compiling on a CPU, paid twice when two workers compile the same program at once).
MJX_MODULES = ("test_sim_env", "test_sim_oracle", "test_sim_expert", "test_sim_export", "test_sim_render",
               "test_closed_loop")
# Likewise the modules that run PyTorch and transformers: importing them takes ~12 s a process here.
TORCH_MODULES = ("test_convert_llava", "test_bench_peers")
# Units are handed out in collection order as workers free up; the longest first keeps the two
# workers finishing together (longest-processing-time order, by the summed test times of a full
# `pytest -n 2 --dist loadgroup tests --durations=0` with ../shared beside the checkout on this
# 2-core machine, 2026-12-25, session 37: test_train 227 s, test_bench_counts 148, mjx 130 (since the
# closed loop stopped compiling a physics step per selector), test_verifier_model 112,
# test_preferences 84, torch 75, test_policy_train 71, test_verifier_report 63, test_bound 39,
# test_bench_latency 38, ...).
LONGEST_FIRST = ("test_train", "test_bench_counts", "mjx", "test_verifier_model", "test_preferences", "torch",
                 "test_policy_train", "test_verifier_report", "test_bound", "test_bench_latency", "test_cpu_linalg",
                 "test_bridge_debug", "test_data_scaling")


def _module(item) -> str:
    return item.module.__name__.rsplit(".", 1)[-1]


def _unit(item) -> str:
    module = _module(item)
    return "mjx" if module in MJX_MODULES else "torch" if module in TORCH_MODULES else module


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_unit(item)))
    rank = {unit: i for i, unit in enumerate(LONGEST_FIRST)}
    # A stable sort: tests keep their order inside a unit, and MJX_MODULES' order inside "mjx".
    mjx_order = {m: i for i, m in enumerate(MJX_MODULES)}
    items.sort(key=lambda it: (rank.get(_unit(it), len(rank)),
                               mjx_order.get(_module(it), 0)))
