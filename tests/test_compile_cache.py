"""The CLI turns JAX's persistent compilation cache on, where the user points it, and off on request."""

import jax

from rmjax import compile_cache


def test_cache_follows_the_environment(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
        assert compile_cache.enable() == str(tmp_path) and jax.config.jax_compilation_cache_dir == str(tmp_path)
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2.5")  # JAX's own setting stands
        compile_cache.enable()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 2.5
        monkeypatch.delenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
        compile_cache.enable()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 1.0
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert compile_cache.enable() == str(tmp_path / "xdg" / "rmjax" / "jax-compilation")
        monkeypatch.setenv(compile_cache.DISABLE_VAR, "0")
        assert compile_cache.enable() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
