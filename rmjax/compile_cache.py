"""JAX's persistent compilation cache, on for every `rmjax` command.

MJX programs take one to two minutes to compile on a CPU and the same programs come back in every
command of a flow (the env step in `sim demos`, `eval sim` and `sweep sim`; the policy sampler in
`prefs generate` and the evaluations). With the cache a second compile of the same program is a
file read: measured on the loaded 2-core CPU, an `eval sim` of 8 envs, 10 steps, greedy, went from 134 s to 30 s.
"""

from __future__ import annotations

import os

DISABLE_VAR = "RMJAX_COMPILE_CACHE"  # set to 0 to turn the cache off


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rmjax", "jax-compilation")


def enable() -> str | None:
    """Point JAX at the cache folder (JAX_COMPILATION_CACHE_DIR if set); returns it, or None when off."""
    if os.environ.get(DISABLE_VAR, "1") == "0":
        return None
    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()
    jax.config.update("jax_compilation_cache_dir", path)
    # Only programs that took a while: caching every small jit would cost more than it saves. JAX's
    # own variable for it, where set, stands (the tests cache everything: their commands recur).
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", 1.0)))
    return path
