"""The simulation oracle: its batched lookahead equals stepping each candidate on its own, and it picks
the candidate that makes the most task progress.

Uses the env tests' task and batch (B = 4 rows: 2 envs x 2 candidates), so the reference steps reuse
their compiled `env.jit.step`.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim_mjx import env as env_lib
from rmjax.select import argmax_pick
from sim_mjx.oracle import SimOracle, with_flipped_grippers

TASK = "put_carrot_on_plate"


@pytest.fixture(scope="module")
def setup():
    env = env_lib.make_env(TASK)
    state4 = env.jit.reset(jax.random.key(0), 4)
    # 2 envs; jitted: MJX data has ~100 arrays, and eager slicing would compile a program for each.
    state = jax.jit(lambda s: jax.tree_util.tree_map(lambda x: x[:2], s))(state4)
    ee = np.asarray(env.jit.observation(state))[:, :3]
    src = np.asarray(env.source_pose(state)[0])
    toward = src - ee
    toward[:, 2] = 0.0  # straight over the table, so neither move hits it
    toward = 0.02 * toward / np.linalg.norm(toward, axis=-1, keepdims=True)  # 2 cm, Bridge's scale
    cands = np.zeros((2, 2, 7), np.float32)
    cands[:, 0, :3], cands[:, 1, :3] = -toward, toward  # candidate 1 moves toward the source
    cands[..., 6] = 1.0  # gripper open
    return env, state, jnp.asarray(cands)


def test_oracle_lookahead_matches_stepping_each_candidate_alone_and_picks_the_best(setup):
    env, state, cands = setup
    oracle = SimOracle(env, lambda rng, obs, instr: cands, lookahead=2)
    # One physics program (MJX compiles slowly on CPU): the oracle's progress table, then its pick.
    tried, got = env_lib.physics_jit(lambda s: oracle.scored(jax.random.key(0), {}, None, s))(state)
    np.testing.assert_array_equal(np.asarray(tried), np.asarray(cands))
    picked = argmax_pick(tried, got)
    rows = jax.jit(lambda s: jax.tree_util.tree_map(lambda x: jnp.repeat(x, 2, axis=0), s))(state)  # envs 0, 0, 1, 1
    flat = cands.reshape(4, 7)
    for _ in range(2):
        rows = env.jit.step(rows, flat)
    # Direct reference: the progress formula in numpy on the states each candidate reached alone.
    ee = np.asarray(env.jit.observation(rows))[:, :3]
    src = np.asarray(env.source_pose(rows)[0])
    goal = np.asarray(env.target_pos(rows)) + [0, 0, env.task.target.support_z + env.task.source.rest_z]
    want = -(np.linalg.norm(ee - src, axis=-1) + 2.0 * np.linalg.norm(src - goal, axis=-1))
    assert not np.asarray(env.jit.success(rows)).any()  # so no success bonus in the reference
    np.testing.assert_allclose(np.asarray(got).reshape(4), want, atol=1e-5)
    # Moving toward the source is the better move in both envs, and the oracle acts on it.
    assert (want.reshape(2, 2)[:, 1] > want.reshape(2, 2)[:, 0]).all()
    np.testing.assert_array_equal(np.asarray(picked), np.asarray(cands[:, 1]))


def test_flipped_grippers_double_the_candidates_and_change_only_the_gripper():
    cands = jnp.asarray(np.random.default_rng(0).uniform(size=(3, 4, 7)).astype(np.float32)).at[..., 6].set(1.0)
    both = np.asarray(with_flipped_grippers(cands))
    assert both.shape == (3, 8, 7)
    np.testing.assert_array_equal(both[:, :4], np.asarray(cands))
    np.testing.assert_array_equal(both[:, 4:, :6], np.asarray(cands)[..., :6])
    assert np.all(both[:, 4:, 6] == 0.0)
