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

from rmjax import actions
from rmjax.actions import ACTION_DIM, NUM_BINS, NUM_NORMALIZED, ActionStats
from rmjax.errors import ConfigError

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


def fit_gaussian(samples: jax.Array, diagonal: bool = False):
    """Mean `[B, 6]` and a square root `S` of the covariance (`S @ S.T = cov`) of the
    translation/rotation dims of `[B, m, 7]`: `[B, 6, m]`, or `[B, 6, 6]` diagonal with `diagonal`.

    The full root is the centred samples over sqrt(m - 1) rather than a Cholesky factor: with
    m <= 6 samples the covariance is singular, and in float32 its Cholesky factor comes out NaN for
    widely spread samples (a fixed jitter small enough not to bias the draws is below the rounding
    noise), which RoboMonkey would then execute. `mean + S @ z`, `z ~ N(0, I_m)`, has exactly the
    sample covariance, needs no factorization and costs less.
    """
    x = samples[..., :NUM_NORMALIZED]
    m = x.shape[-2]
    if m < 2:
        raise ConfigError(f"a Gaussian fit needs at least 2 samples per state, got {m}")
    mean = x.mean(axis=-2)
    root = jnp.swapaxes(x - mean[..., None, :], -1, -2) / jnp.sqrt(jnp.asarray(m - 1, x.dtype))  # [B, 6, m]
    if diagonal:
        std = jnp.sqrt(jnp.sum(root * root, axis=-1))  # [B, 6]
        root = std[..., :, None] * jnp.eye(NUM_NORMALIZED, dtype=x.dtype)
    return mean, root


def gaussian_candidates(rng: jax.Array, samples: jax.Array, n: int, diagonal: bool = False) -> jax.Array:
    """`n` draws from the Gaussian fitted to `samples [B, m, 7]`, gripper by vote: `[B, n, 7]`."""
    mean, root = fit_gaussian(samples, diagonal)
    z = jax.random.normal(rng, (samples.shape[0], n, root.shape[-1]), dtype=samples.dtype)
    head = mean[:, None, :] + jnp.einsum("bij,bnj->bni", root, z)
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
        return self.draw(draw_rng, self.seeds(base_rng, observations, instructions, temperature), n)

    def seeds(self, rng, observations, instructions, temperature=1.0):
        """The `num_base` base-policy samples `[B, num_base, 7]` the Gaussian is fitted on."""
        return self.base.sample(rng, observations, instructions, self.num_base, temperature)

    def draw(self, rng, seeds, n):
        """`n` draws `[B, n, 7]` from the Gaussian fitted on `seeds`. Drawing a large n in parts from
        the same seeds (same `seeds` rng) keeps it one Gaussian, as one `sample` call would."""
        drawn = gaussian_candidates(rng, seeds, n, self.diagonal)
        return drawn if self.stats is None else clip_to_box(drawn, self.stats)
