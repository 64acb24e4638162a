"""Shared test set-up. Sharding tests need 8 simulated CPU devices; that must be set before jax loads."""

import os
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
# One fresh persistent compilation cache per test session, shared with the CLI subprocesses some tests
# start: MJX programs compile for minutes on a CPU, and the same ones recur across tests.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="rmjax-jax-cache-"))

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
