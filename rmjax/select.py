"""Test-time action selection: RoboMonkey and the baselines it is compared with.

RoboMonkey, each control step, batched over envs (DESIGN.md §1):

    N̂ policy samples at temperature T -> gripper by majority vote -> Gaussian fit of dims 0..5
    (full covariance, or diagonal) -> K̂ candidates, clipped to the q01..q99 box -> verifier
    scores -> argmax

Every selector has one signature, so evaluations can swap them:

    select(rng, observations, instructions) -> actions [B, 7]

`score_fn(observations, instructions, candidates [B, K, 7]) -> rewards [B, K]` is the verifier
(higher is better). The NRMSE oracle needs the expert action and exists for offline reports; the
simulation oracle lives with the closed-loop evaluation, which owns the environment.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from rmjax import actions
from rmjax.actions import NUM_NORMALIZED, ActionStats
from rmjax.errors import ConfigError
from rmjax.samplers import Observations, Sampler, clip_to_box, gaussian_candidates, majority_gripper

ScoreFn = Callable[[Observations, jax.Array, jax.Array], jax.Array]


def argmax_pick(candidates: jax.Array, rewards: jax.Array) -> jax.Array:
    """The candidate `[B, K, 7]` with the highest reward `[B, K]` -> `[B, 7]`."""
    return jnp.take_along_axis(candidates, jnp.argmax(rewards, axis=-1)[:, None, None], axis=1)[:, 0]


@dataclasses.dataclass(frozen=True)
class RoboMonkey:
    policy: Sampler
    score_fn: ScoreFn
    stats: ActionStats
    num_samples: int = 5  # N̂
    num_candidates: int = 16  # K̂
    temperature: float = 1.0
    diagonal: bool = False

    def __post_init__(self):
        if self.num_samples < 2:
            raise ConfigError(f"RoboMonkey needs N̂ >= 2 policy samples for a Gaussian, got {self.num_samples}")
        if self.num_candidates < 1:
            raise ConfigError(f"K̂ must be >= 1, got {self.num_candidates}")

    def candidates(self, rng, observations, instructions) -> jax.Array:
        """The K̂ clipped candidates `[B, K̂, 7]` (gripper by vote over the N̂ samples)."""
        sample_rng, draw_rng = jax.random.split(rng)
        samples = self.policy.sample(sample_rng, observations, instructions, self.num_samples, self.temperature)
        drawn = gaussian_candidates(draw_rng, samples, self.num_candidates, self.diagonal)
        return clip_to_box(drawn, self.stats)

    def select(self, rng, observations, instructions) -> jax.Array:
        cands = self.candidates(rng, observations, instructions)
        return argmax_pick(cands, self.score_fn(observations, instructions, cands))


@dataclasses.dataclass(frozen=True)
class Greedy:
    """One sample at temperature 0."""

    policy: Sampler

    def select(self, rng, observations, instructions):
        return self.policy.sample(rng, observations, instructions, 1, 0.0)[:, 0]


@dataclasses.dataclass(frozen=True)
class SampleAndVerify:
    """Policy sampling + verifier, without the Gaussian: score the N̂ samples themselves."""

    policy: Sampler
    score_fn: ScoreFn
    num_samples: int = 16
    temperature: float = 1.0

    def select(self, rng, observations, instructions):
        cands = self.policy.sample(rng, observations, instructions, self.num_samples, self.temperature)
        return argmax_pick(cands, self.score_fn(observations, instructions, cands))


@dataclasses.dataclass(frozen=True)
class MajorityVote:
    """Mean of the N̂ samples' dims 0..5 with the gripper by majority vote."""

    policy: Sampler
    num_samples: int = 16
    temperature: float = 1.0

    def select(self, rng, observations, instructions):
        s = self.policy.sample(rng, observations, instructions, self.num_samples, self.temperature)
        return jnp.concatenate([s[..., :NUM_NORMALIZED].mean(axis=1), majority_gripper(s)[:, None]], axis=-1)


@dataclasses.dataclass(frozen=True)
class RandomChoice:
    """One of the N̂ policy samples, uniformly."""

    policy: Sampler
    num_samples: int = 16
    temperature: float = 1.0

    def select(self, rng, observations, instructions):
        sample_rng, pick_rng = jax.random.split(rng)
        s = self.policy.sample(sample_rng, observations, instructions, self.num_samples, self.temperature)
        idx = jax.random.randint(pick_rng, (s.shape[0],), 0, self.num_samples)
        return jnp.take_along_axis(s, idx[:, None, None], axis=1)[:, 0]


def nrmse_oracle(candidates: jax.Array, a_star: jax.Array, stats: ActionStats) -> jax.Array:
    """Offline oracle: the candidate `[B, K, 7]` of lowest NRMSE to `a* [B, 7]` -> `[B, 7]`."""
    return argmax_pick(candidates, -actions.nrmse(candidates, a_star[:, None, :], stats))
