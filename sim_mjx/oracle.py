"""The simulation oracle: try every candidate in a copy of the env, keep the one that got furthest.

Ours, not the paper's. Each control step, for a batch of B envs and K candidate actions `[B, K, 7]`
(any proposal: RoboMonkey's Gaussian candidates by default), the env state is copied K times, every
copy holds its candidate for `lookahead` control steps (actions are EEF deltas, so holding one is an
open-loop straight-line move), and the candidate whose copy ends with the highest `task_progress`
is acted on in the real env. It is the best a verifier scoring the same candidates could do with a
perfect model of the next `lookahead` steps, so it bounds what a learned verifier can buy.

The copies are stepped as one batch of B * K envs inside the caller's jit (`sim_mjx.env.physics_jit`,
as for any program that steps physics); nothing leaves the device.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from rmjax.select import argmax_pick
from sim_mjx import control
from sim_mjx.env import Env, EnvState

# Weight of the source's distance to its goal against the gripper's distance to the source: moving
# the object toward the goal matters more than hovering near it, so carrying beats reaching.
PLACE_WEIGHT = 2.0
# A success is worth more than any distance change one candidate can make in a few steps (< 0.3 m).
SUCCESS_BONUS = 1.0


def task_progress(env: Env, state: EnvState) -> jax.Array:
    """float `[B]`, higher is closer to done: -(|gripper - source| + 2 |source - goal|) + success.

    The goal is the source's resting point on the target (its support surface plus the source's own
    rest height). Before a grasp only the reach term can change; once the source is held both move
    together and the place term dominates; letting go on the target adds the success bonus.
    """
    src_pos, _ = env.source_pose(state)
    goal = env.target_pos(state) + jnp.array([0.0, 0.0, env.task.target.support_z + env.task.source.rest_z])
    ee = jax.vmap(lambda d: control.ee_pose(env.model, d, env.idx)[0])(state.data)
    reach = jnp.linalg.norm(ee - src_pos, axis=-1)
    place = jnp.linalg.norm(src_pos - goal, axis=-1)
    return -(reach + PLACE_WEIGHT * place) + SUCCESS_BONUS * env.success(state).astype(jnp.float32)


def rollout_progress(env: Env, state: EnvState, candidates: jax.Array, lookahead: int) -> jax.Array:
    """Progress `[B, K]` after each env copy holds its candidate `[B, K, 7]` for `lookahead` steps."""
    b, k = candidates.shape[:2]
    copies = jax.tree_util.tree_map(lambda x: jnp.repeat(x, k, axis=0), state)  # env i's copies: rows i*K..
    flat = candidates.reshape(b * k, candidates.shape[-1])
    copies = jax.lax.fori_loop(0, lookahead, lambda _, s: env.step(s, flat), copies)
    return task_progress(env, copies).reshape(b, k)


def with_flipped_grippers(candidates: jax.Array) -> jax.Array:
    """`[B, K, 7]` -> `[B, 2K, 7]`: the candidates, then the same with the gripper command 1 - g."""
    return jnp.concatenate([candidates, candidates.at[..., -1].set(1.0 - candidates[..., -1])], axis=1)


@dataclasses.dataclass(frozen=True)
class SimOracle:
    """Selector that needs the env state: `select(rng, observations, instructions, env_state)`.

    propose(rng, observations, instructions) -> candidates `[B, K, 7]`. With `both_grippers`, each
    candidate is also tried with the gripper command flipped (2K copies): RoboMonkey's candidates share
    one voted gripper, so without it the oracle can move the arm but never choose when to grasp.
    """

    env: Env
    propose: Callable[[jax.Array, dict, jax.Array], jax.Array]
    lookahead: int = 1
    both_grippers: bool = False
    needs_env_state = True

    def scored(self, rng, observations, instructions, env_state: EnvState) -> tuple[jax.Array, jax.Array]:
        """The candidates tried `[B, K', 7]` (K' = 2K with `both_grippers`) and their progress `[B, K']`."""
        cands = self.propose(rng, observations, instructions)
        if self.both_grippers:
            cands = with_flipped_grippers(cands)
        return cands, rollout_progress(self.env, env_state, cands, self.lookahead)

    def select(self, rng, observations, instructions, env_state: EnvState) -> jax.Array:
        return argmax_pick(*self.scored(rng, observations, instructions, env_state))
