"""Batched Cholesky, triangular solve and LU on the CPU without jaxlib 0.10's LAPACK deadlock.

jaxlib < 0.11 runs a batched LAPACK call (potrf, trsm, getrf) by splitting the batch over XLA's CPU
thread pool and blocking the calling pool thread until the pieces finish. When every pool thread is
such a caller, which happens once several batched calls run at the same time inside a loop, nothing
is left to run the pieces and the program hangs with all threads asleep. MJX meets this on every step
(the mass matrix and the Newton solver are Cholesky-factored, our IK solves with LU): on a 2-core CPU
batches of 224, 240, 248 and 256 envs each hung on their first step (192 ran). jaxlib 0.11.2 ran 256
envs (BENCHMARKS.md); a public report says 0.11 runs the batch inline.

`install()` (called by the packages that factor batched matrices) lowers the three primitives on the
CPU to code that XLA compiles itself, under jaxlib < 0.11 only: Cholesky of a real matrix of order
<= `UNROLL_MAX_ORDER` unrolled at trace time, entry by entry (XLA's own CholeskyOp, a while loop
over columns, made a 64-env MJX step 2.1x slower: 143 -> 304 ms), larger or complex ones by XLA's
CholeskyOp; triangular solve by XLA's TriangularSolveOp; LU by JAX's own blocked LU. GPUs are
untouched. A control step then costs 1.6x LAPACK's time at 8 envs and 1.1-1.2x at 16, is within 4%
(or faster) from 64 on, compiles about 7 s longer, and runs 256 envs (where LAPACK hung) and 1,024
(`experiments/bench_cpu_linalg.py`; BENCHMARKS.md, "MJX on the CPU").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

UNROLL_MAX_ORDER = 32  # the unrolled program has ~order^3 / 6 multiply-adds; MJX's matrices are 14x14 here


def needed() -> bool:
    """True where the LAPACK kernels can deadlock: jaxlib < 0.11 (the CPU lowering only)."""
    return jax.__version_info__ < (0, 11)


def cholesky_unrolled(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of `a [..., n, n]` (lower triangle read), entry by entry, row by row:
    L[i, j] = (a[i, j] - sum_k<j L[i, k] L[j, k]) / L[j, j], each entry a [...] array. All NaN where
    a leading minor is not positive, as the LAPACK lowering returns.

    Entry-wise arrays over the batch let XLA fuse the factorization into a few loops over the batch.
    Column-at-a-time versions (an [..., n] slice per step) were 1.3-6x slower than this at 64 and 256
    matrices of order 14, though faster at 16 (BENCHMARKS.md, "MJX on the CPU")."""
    n = a.shape[-1]
    zero = jnp.zeros(a.shape[:-2], a.dtype)
    low: list[list[jax.Array]] = []
    ok = jnp.ones(a.shape[:-2], bool)
    for i in range(n):
        row: list[jax.Array] = []
        for j in range(i + 1):
            lj = row if j == i else low[j]
            s = a[..., i, j] - sum((row[k] * lj[k] for k in range(j)), zero)
            if j == i:
                ok = ok & (s > 0)
                row.append(jnp.sqrt(jnp.where(s > 0, s, 1.0)))
            else:
                row.append(s / low[j][j])
        low.append(row)
    out = jnp.stack([jnp.stack(r + [zero] * (n - len(r)), axis=-1) for r in low], axis=-2)
    return jnp.where(ok[..., None, None], out, jnp.nan)


def _cholesky_lowering(ctx, x):
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    (aval,) = ctx.avals_in
    if aval.shape[-1] <= UNROLL_MAX_ORDER and not np.issubdtype(aval.dtype, np.complexfloating):
        return mlir.lower_fun(cholesky_unrolled, multiple_results=False)(ctx, x)
    return linalg._cholesky_lowering(ctx, x)


@functools.lru_cache(maxsize=None)
def install() -> bool:
    """Registers the CPU lowerings above where `needed()`; idempotent. Returns whether they are in place.

    Programs lowered before the call keep LAPACK, so call it at import, before anything is jitted."""
    if not needed():
        return False
    # JAX's default (non-CPU) lowering rules are private; jax is pinned and this runs only below 0.11.
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    mlir.register_lowering(linalg.cholesky_p, _cholesky_lowering, platform="cpu")
    mlir.register_lowering(linalg.triangular_solve_p, linalg._triangular_solve_lowering, platform="cpu")
    mlir.register_lowering(linalg.lu_p, mlir.lower_fun(linalg._lu_python, multiple_results=True),
                           platform="cpu")
    return True
