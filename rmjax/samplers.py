"""The policy interface every candidate-action source implements, and the policy-free samplers.

A sampler maps a batch of observations and instructions to `n` continuous, un-normalized Bridge
actions per state:

    sample(rng, observations, instructions, n, temperature) -> actions [B, n, 7]

- `observations`: a dict with `"image"` uint8 `[B, H, W, 3]` and `"state"` float32 `[B, 7]`;
- `instructions`: int32 `[B, L]` byte tokens from `rmjax.instructions.encode_instructions`;
- `temperature`: 0 means greedy where the sampler has a mode (the base policy).

Ours are pure and jit-able (`n` static). A policy served elsewhere (Octo, OpenVLA behind an HTTP
endpoint) plugs in by implementing the same method in plain Python; it is then not jit-able, which
only the callers that jit through the sampler care about (see README, "Plugging in a policy").
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Protocol

import jax
import jax.numpy as jnp

from rmjax import actions, cpu_linalg
from rmjax.actions import ACTION_DIM, NUM_BINS, NUM_NORMALIZED, ActionStats
from rmjax.errors import ConfigError

cpu_linalg.install()  # fit_gaussian factors a covariance per state

Observations = Mapping[str, jax.Array]


class Sampler(Protocol):
    def sample(self, rng: jax.Array, observations: Observations, instructions: jax.Array, n: int,
               temperature: float) -> jax.Array:
        """`n` candidate actions per state: float32 `[B, n, 7]`, un-normalized."""
        ...


def _batch_size(observations: Observations) -> int:
    return observations["state"].shape[0]


@dataclasses.dataclass(frozen=True)
class RandomSampler:
    """Uniform action tokens per dim, decoded to bin centres (the paper's random sampling)."""

    stats: ActionStats = actions.BRIDGE_V2_STATS

    def sample(self, rng, observations, instructions, n, temperature=1.0):
        del instructions, temperature  # uniform: nothing to condition on
        bins = jax.random.randint(rng, (_batch_size(observations), n, ACTION_DIM), 1, NUM_BINS + 1)
        return actions.unnormalize(actions.bins_to_normalized(bins), self.stats)


def majority_gripper(samples: jax.Array) -> jax.Array:
    """Gripper by majority vote over samples `[B, m, 7]` -> `[B]` in {0, 1}; ties open (1)."""
    closed = jnp.sum(samples[..., -1] < 0.5, axis=-1)
    return jnp.where(2 * closed > samples.shape[-2], 0.0, 1.0).astype(samples.dtype)


def clip_to_box(candidates: jax.Array, stats: ActionStats) -> jax.Array:
    """Dims 0..5 of `[..., 7]` clipped to the dataset's q01..q99 box; the gripper is left alone."""
    head = jnp.clip(candidates[..., :NUM_NORMALIZED], stats.q01[:NUM_NORMALIZED], stats.q99[:NUM_NORMALIZED])
    return jnp.concatenate([head, candidates[..., NUM_NORMALIZED:]], axis=-1)


def fit_gaussian(samples: jax.Array, diagonal: bool = False, jitter: float = 1e-10):
    """Mean `[B, 6]` and Cholesky factor `[B, 6, 6]` of the translation/rotation dims of `[B, m, 7]`.

    With few samples (m <= 6) the sample covariance is singular; `jitter * I` keeps the factor
    real, in squared action units (1e-10 is 1e-5 in each dim, far below a token bin).
    """
    x = samples[..., :NUM_NORMALIZED]
    m = x.shape[-2]
    if m < 2:
        raise ConfigError(f"a Gaussian fit needs at least 2 samples per state, got {m}")
    mean = x.mean(axis=-2)
    centered = x - mean[..., None, :]
    cov = jnp.einsum("bmi,bmj->bij", centered, centered) / (m - 1)
    if diagonal:
        cov = cov * jnp.eye(NUM_NORMALIZED, dtype=cov.dtype)
    chol = jnp.linalg.cholesky(cov + jitter * jnp.eye(NUM_NORMALIZED, dtype=cov.dtype))
    return mean, chol


def gaussian_candidates(rng: jax.Array, samples: jax.Array, n: int, diagonal: bool = False) -> jax.Array:
    """`n` draws from the Gaussian fitted to `samples [B, m, 7]`, gripper by vote: `[B, n, 7]`."""
    mean, chol = fit_gaussian(samples, diagonal)
    z = jax.random.normal(rng, (samples.shape[0], n, NUM_NORMALIZED), dtype=samples.dtype)
    head = mean[:, None, :] + jnp.einsum("bij,bnj->bni", chol, z)
    grip = jnp.broadcast_to(majority_gripper(samples)[:, None, None], (samples.shape[0], n, 1))
    return jnp.concatenate([head, grip], axis=-1)


@dataclasses.dataclass(frozen=True)
class GaussianSampler:
    """Gaussian perturbation: fit mean and covariance of dims 0..5 on `num_base` samples of `base`,
    majority-vote the gripper, draw `n`. `temperature` is the base policy's.

    With `stats`, draws are clipped to its q01..q99 box, as RoboMonkey's candidates are: a Gaussian has
    unbounded tails, and on a dim the data barely moves in (a near-zero range) one draw outside the
    box is many ranges away, which NRMSE, normalized by that range, turns into a huge error.
    """

    base: Sampler
    num_base: int = 4
    diagonal: bool = False
    stats: ActionStats | None = None

    def sample(self, rng, observations, instructions, n, temperature=1.0):
        base_rng, draw_rng = jax.random.split(rng)
        seeds = self.base.sample(base_rng, observations, instructions, self.num_base, temperature)
        drawn = gaussian_candidates(draw_rng, seeds, n, self.diagonal)
        return drawn if self.stats is None else clip_to_box(drawn, self.stats)
