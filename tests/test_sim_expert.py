"""Scripted experts succeed on a small batch, with Bridge-like actions, deterministically per seed.

The 256-episode success rates live in BENCHMARKS.md (`python -m sim_mjx.expert --task all`); CI runs
four episodes of the task the env tests already compiled, plus the other tasks when
RMJAX_SLOW_TESTS=1 (each further task costs one more MJX compile, about half a minute here).
"""

import os

import jax
import numpy as np
import pytest

from sim_mjx import env as env_lib, expert, tasks

B = 4  # the env tests' batch size, so the compiled step is shared
_ALL = os.environ.get("RMJAX_SLOW_TESTS") == "1"


def _params():
    for name in tasks.TASK_NAMES:
        marks = () if name == "put_carrot_on_plate" or _ALL else (
            pytest.mark.skip(reason="set RMJAX_SLOW_TESTS=1 for every task's expert"),)
        yield pytest.param(name, marks=marks)


@pytest.fixture(scope="module")
def carrot_run():
    env = env_lib.make_env("put_carrot_on_plate")
    return env, expert.run_episodes(env, jax.random.key(7), B)


@pytest.mark.parametrize("task", list(_params()))
def test_expert_succeeds(task, carrot_run):
    if task == "put_carrot_on_plate":
        env, (state, actions, obs, success) = carrot_run
    else:
        env = env_lib.make_env(task)
        state, actions, obs, success = expert.run_episodes(env, jax.random.key(7), B)
    assert actions.shape == (env.config.max_episode_steps, B, 7) and obs.shape == actions.shape
    assert int(np.sum(success)) >= B - 1, np.asarray(success)
    actions = np.asarray(actions)
    # Bridge-like actions: centimetre-scale translations, binary gripper, both gripper states used.
    assert np.abs(actions[..., :3]).max() < 0.035
    assert set(np.unique(actions[..., 6])) == {0.0, 1.0}


def test_expert_is_deterministic(carrot_run):
    env, (_, actions, _, _) = carrot_run
    _, again, _, _ = expert.run_episodes(env, jax.random.key(7), B, steps=3)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(actions[:3]))
