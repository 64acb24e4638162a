"""Synthetic preference groups: N policy samples per state -> k-means to K -> labelled group.

For each `(s, a*, I)` tuple, the generator draws N candidate actions, clusters their normalized
values with k-means (k-means++ initialization, batched over states in JAX), and keeps, for each
of the K centroids, the *sampled* action nearest to it, so every training action is one the
policy really produced. Exact duplicates are never kept twice: a group holds at most as many
valid actions as there are distinct samples, the rest of its K slots are masked invalid.

A group implies its C(K,2) comparisons (winner = lower NRMSE to a*, Δ* = the NRMSE gap); pairs of
equal NRMSE are ties and are not counted as comparisons.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rmjax import actions
from rmjax.actions import ActionStats


def _sq_dists(x: jax.Array, centers: jax.Array) -> jax.Array:
    """Squared distances `[N, K]` between points `[N, D]` and centers `[K, D]`."""
    return jnp.sum((x[:, None, :] - centers[None, :, :]) ** 2, axis=-1)


def kmeans_pp_init(rng: jax.Array, x: jax.Array, k: int) -> jax.Array:
    """k-means++ seeding of one point set `[N, D]` -> centers `[K, D]`.

    Each new center is a sample drawn with probability proportional to its squared distance to
    the nearest chosen center. When every point coincides with a center already (fewer distinct
    points than K), the draw falls back to uniform; those repeated centers are dropped later by
    the representative step, which never keeps an exact duplicate.
    """
    n = x.shape[0]
    keys = jax.random.split(rng, k)
    first = x[jax.random.randint(keys[0], (), 0, n)]
    centers = jnp.zeros((k, x.shape[1]), x.dtype).at[0].set(first)
    d2 = jnp.sum((x - first) ** 2, axis=-1)

    def body(i, carry):
        centers, d2 = carry
        total = jnp.sum(d2)
        logits = jnp.where(total > 0, jnp.log(jnp.maximum(d2, 1e-30)), jnp.zeros_like(d2))
        logits = jnp.where((total > 0) & (d2 <= 0), -jnp.inf, logits)
        idx = jax.random.categorical(keys[i], logits)
        c = x[idx]
        return centers.at[i].set(c), jnp.minimum(d2, jnp.sum((x - c) ** 2, axis=-1))

    centers, _ = jax.lax.fori_loop(1, k, body, (centers, d2))
    return centers


def kmeans(rng: jax.Array, x: jax.Array, k: int, iters: int = 20) -> jax.Array:
    """Lloyd's k-means on `[N, D]` from k-means++ seeds, a fixed number of iterations -> `[K, D]`.

    A cluster that loses all its points keeps its previous center (no re-seeding), so the result
    is a pure function of `rng` and `x`.
    """
    centers = kmeans_pp_init(rng, x, k)

    def step(centers, _):
        assign = jnp.argmin(_sq_dists(x, centers), axis=1)  # [N]
        onehot = jax.nn.one_hot(assign, k, dtype=x.dtype)  # [N, K]
        counts = onehot.sum(0)  # [K]
        sums = onehot.T @ x  # [K, D]
        new = jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1)[:, None], centers)
        return new, None

    centers, _ = jax.lax.scan(step, centers, None, length=iters)
    return centers


def representatives(points: jax.Array, raw: jax.Array, centers: jax.Array):
    """For each center, the nearest sample not yet kept and not an exact duplicate of a kept one.

    points `[N, D]` (normalized, for distances), raw `[N, 7]` (for exact-duplicate checks),
    centers `[K, D]` -> (indices `[K]` int32, valid `[K]` bool). Invalid slots point at index 0.
    """
    d2 = _sq_dists(points, centers)  # [N, K]
    same = jnp.all(raw[:, None, :] == raw[None, :, :], axis=-1)  # [N, N] exact duplicates

    def pick(taken, col):
        score = jnp.where(taken, jnp.inf, col)
        idx = jnp.argmin(score)
        ok = ~taken[idx]
        taken = jnp.where(ok, taken | same[idx], taken)
        return taken, (jnp.where(ok, idx, 0).astype(jnp.int32), ok)

    _, (idx, valid) = jax.lax.scan(pick, jnp.zeros(points.shape[0], bool), d2.T)
    return idx, valid


def make_clusterer(stats: ActionStats, k: int, iters: int = 20):
    """A jitted `(rng, samples [B, N, 7], a* [B, 7]) -> (actions [B, K, 7], nrmse [B, K], valid [B, K])`.

    Samples are raw actions; clustering runs on their normalized values; each kept action is one
    of the samples and its NRMSE is against a*. Invalid slots hold zeros and NRMSE 0. The dataset's
    statistics are constants of the compiled function (one per run).
    """

    @jax.jit
    def cluster(rng, samples, a_star):
        norm = actions.normalize(samples, stats)
        keys = jax.random.split(rng, samples.shape[0])

        def one(key, pts, raw):
            return representatives(pts, raw, kmeans(key, pts, k, iters))

        idx, valid = jax.vmap(one)(keys, norm, samples)
        chosen = jnp.take_along_axis(samples, idx[..., None], axis=1)  # [B, K, 7]
        chosen = jnp.where(valid[..., None], chosen, 0.0)
        err = actions.nrmse(chosen, a_star[:, None, :], stats)
        return chosen, jnp.where(valid, err, 0.0), valid

    return cluster


def comparison_counts(nrmse: np.ndarray, valid: np.ndarray) -> tuple[int, int]:
    """(comparisons, ties) among the valid actions of one group: nrmse `[K]`, valid `[K]`."""
    e = np.asarray(nrmse)[np.asarray(valid, bool)]
    i, j = np.triu_indices(len(e), k=1)
    ties = int(np.sum(e[i] == e[j]))
    return len(i) - ties, ties


def pairs(nrmse: np.ndarray, valid: np.ndarray):
    """The implied comparisons of one group: (winner idx, loser idx, Δ*) arrays, ties left out."""
    e = np.asarray(nrmse, dtype=np.float64)
    i, j = np.triu_indices(len(e), k=1)
    keep = np.asarray(valid, bool)[i] & np.asarray(valid, bool)[j] & (e[i] != e[j])
    i, j = i[keep], j[keep]
    win = np.where(e[i] < e[j], i, j)
    lose = np.where(e[i] < e[j], j, i)
    return win, lose, np.abs(e[i] - e[j])
