"""The CLI turns JAX's persistent compilation cache on, where the user points it, and off on request."""

import jax

from rmjax import compile_cache


def test_cache_follows_the_environment(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
        assert compile_cache.enable() == str(tmp_path) and jax.config.jax_compilation_cache_dir == str(tmp_path)
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert compile_cache.enable() == str(tmp_path / "xdg" / "rmjax" / "jax-compilation")
        monkeypatch.setenv(compile_cache.DISABLE_VAR, "0")
        assert compile_cache.enable() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
