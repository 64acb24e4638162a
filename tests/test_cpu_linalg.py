"""rmjax.cpu_linalg: the CPU lowerings that replace jaxlib 0.10's deadlocking batched LAPACK calls
agree with a float64 numpy reference, keep LAPACK's NaN-on-failure, leave no LAPACK call in the
program, and run the pattern that hung (several batched factorizations inside a loop)."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim_mjx  # noqa: F401  (installs the lowerings, as every sim program does)
from rmjax import cpu_linalg

ON_CPU = jax.default_backend() == "cpu"


def _spd(rng, batch, n):
    x = rng.normal(size=(batch, n, n))
    return (x @ x.transpose(0, 2, 1) + n * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 6, 14, 40])  # 40 > UNROLL_MAX_ORDER: XLA's CholeskyOp
def test_factorizations_match_numpy(n):
    rng = np.random.default_rng(n)
    a = _spd(rng, 5, n)
    b = rng.normal(size=(5, n, 3)).astype(np.float32)
    a64 = a.astype(np.float64)
    chol = np.asarray(jax.jit(jnp.linalg.cholesky)(a))
    np.testing.assert_allclose(chol, np.linalg.cholesky(a64), atol=2e-5 * n, rtol=1e-5)
    tri = jax.jit(lambda l, y: jax.scipy.linalg.solve_triangular(l, y, lower=True))(chol, b)
    np.testing.assert_allclose(np.tril(chol) @ np.asarray(tri), b, atol=1e-4)
    x = np.asarray(jax.jit(jnp.linalg.solve)(a, b))  # LU
    np.testing.assert_allclose(x, np.linalg.solve(a64, b), atol=1e-5, rtol=1e-4)


def test_cholesky_of_a_non_positive_matrix_is_nan():
    """LAPACK's lowering turns a failed factor into NaN (lower triangle); the unrolled one must too,
    and leave the good matrices of the batch alone."""
    a = np.array([[[1.0, 2.0], [2.0, 1.0]], [[4.0, 0.0], [0.0, 9.0]], [[0.0, 0.0], [0.0, 1.0]]],
                 np.float32)
    got = np.asarray(jax.jit(jnp.linalg.cholesky)(a))
    assert np.isnan(got[0][np.tril_indices(2)]).all() and np.isnan(got[2][np.tril_indices(2)]).all()
    np.testing.assert_array_equal(got[1], [[2.0, 0.0], [0.0, 3.0]])


@pytest.mark.skipif(not (ON_CPU and cpu_linalg.needed()), reason="only jaxlib < 0.11 on the CPU")
def test_no_lapack_call_is_left():
    a = jnp.ones((8, 14, 14))
    for fn in (jnp.linalg.cholesky, lambda m: jax.scipy.linalg.solve_triangular(m, m, lower=True),
               lambda m: jnp.linalg.solve(m, m)):
        assert "lapack" not in jax.jit(fn).lower(a).as_text()


@pytest.mark.skipif(not ON_CPU, reason="the deadlock is in the CPU runtime")
def test_concurrent_batched_factorizations_in_a_loop_finish():
    """Four independent batched Cholesky/solve pairs per loop iteration: with jaxlib 0.10.2's LAPACK
    lowering this hung on a 2-core CPU every time it was run (a batch of 224+ MJX envs hit the same)."""
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp
        import sim_mjx  # installs rmjax.cpu_linalg
        def body(i, ms):
            return [0.5 * m + 0.5 * jnp.linalg.cholesky(m) @ jnp.swapaxes(jnp.linalg.cholesky(m), -1, -2)
                    + 1e-3 * jnp.linalg.solve(m, m) for m in ms]
        ms = [jnp.eye(14)[None].repeat(4096, 0) * (k + 2) for k in range(4)]
        out = jax.jit(lambda ms: jax.lax.fori_loop(0, 5, body, ms))(ms)
        print(float(sum(o.sum() for o in out)))
    """)
    try:
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        pytest.fail("batched factorizations in a loop hung (the jaxlib < 0.11 LAPACK deadlock)")
    assert done.returncode == 0, done.stderr[-2000:]
    assert np.isfinite(float(done.stdout.split()[-1]))
