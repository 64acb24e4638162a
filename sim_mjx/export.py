"""Scripted-expert demonstrations exported as Bridge-format RLDS (`rmjax sim demos`).

Each episode is one env of a batch run by the task's expert for the env's horizon: per step the
primary camera image (the JAX ray-caster), the 7-dim end-effector state, the applied 7-dim Bridge
action and the task's instruction. Only successful episodes are kept, as in a demonstration
dataset; batches are run until `episodes` successes are in hand (or `max_attempts` x as many
episodes were tried, which is an error). The result is read by `data_pipeline` exactly like
real Bridge V2.
"""

from __future__ import annotations

import sys
from typing import Iterator, Sequence

import jax
import numpy as np

from rmjax.config import SEED_LIMIT
from rmjax.errors import ConfigError, DataError
from data_pipeline.rlds_writer import BRIDGE_VIEWS, bridge_features, check_target, make_episode, write_rlds
from sim_mjx import expert as expert_lib
from sim_mjx import tasks as tasks_lib
from sim_mjx.env import make_env


def rollout(task: str, key: jax.Array, batch_size: int, image_size: int, steps: int | None = None) -> dict:
    """One batch of expert episodes with images: numpy images `[T, B, H, W, 3]`, states `[T, B, 7]`,
    actions `[T, B, 7]`, success `[B]`."""
    env = make_env(task, image_size=image_size)
    init, act = expert_lib.jitted(env, expert_lib.ExpertConfig())
    k_env, k_exp = jax.random.split(key)
    state = env.jit.reset(k_env, batch_size)
    es = init(k_exp, batch_size)
    images, states, actions = [], [], []
    for _ in range(steps or env.config.max_episode_steps):
        images.append(np.asarray(env.jit.render(state)))
        states.append(np.asarray(env.jit.observation(state)))
        action, es = act(es, state)
        actions.append(np.asarray(action))
        state = env.jit.step(state, action)
    return {"images": np.stack(images), "states": np.stack(states), "actions": np.stack(actions),
            "success": np.asarray(env.jit.success(state)), "instruction": env.instruction}


def demo_episodes(task: str, episodes: int, seed: int = 0, image_size: int = 64, batch_size: int = 8,
                  max_attempts: int = 4, progress: bool = False) -> Iterator[dict]:
    """`episodes` successful expert episodes of `task`, as `rlds_writer.make_episode` dicts."""
    kept = tried = batch = 0
    while kept < episodes:
        if tried >= max_attempts * episodes:
            raise DataError(f"the {task} expert succeeded in only {kept} of {tried} episodes; "
                            f"wanted {episodes}", feature="success")
        roll = rollout(task, jax.random.fold_in(jax.random.key(seed), batch), batch_size, image_size)
        for b in np.flatnonzero(roll["success"]):
            if kept == episodes:
                break
            yield make_episode(images={"image_0": roll["images"][:, b]}, states=roll["states"][:, b],
                               actions=roll["actions"][:, b], instruction=roll["instruction"], episode_id=kept,
                               file_path=f"sim_mjx/{task}/seed{seed}/batch{batch}/env{b}")
            kept += 1
        tried += batch_size
        batch += 1
        if progress:
            print(f"sim demos {task}: {kept}/{episodes} kept of {tried} run", file=sys.stderr)


def export_demos(tasks: Sequence[str], episodes: int, out: str, image_size: int = 64, seed: int = 0,
                 batch_size: int = 8, progress: bool = False, val_episodes: int = 0) -> str:
    """Write `episodes` demos per task into one dataset `out/bridge_dataset/1.0.0` (split `train`), and
    `val_episodes` more per task, from the same rollouts, into split `val`."""
    unknown = [t for t in tasks if t not in tasks_lib.TASKS]
    if unknown:
        raise ConfigError(f"unknown tasks {unknown}; choose from {sorted(tasks_lib.TASKS)} or 'all'")
    if episodes < 1 or val_episodes < 0 or image_size < 8 or batch_size < 1:
        raise ConfigError(f"need episodes >= 1, val episodes >= 0, image_size >= 8 and batch_size >= 1, got "
                          f"{episodes}, {val_episodes}, {image_size} and {batch_size}")
    if seed + 1000 * (len(tasks) - 1) >= SEED_LIMIT:  # task i's episodes use seed + 1000 i
        raise ConfigError(f"seed {seed} is too large for {len(tasks)} tasks: each uses seed + 1000 x its index, "
                          f"which must stay below 2**32")
    check_target(out)  # before minutes of simulating, not after
    splits: dict[str, list] = {"train": [], "val": []}
    for i, task in enumerate(tasks):
        # The full batch even when fewer episodes are wanted: one compiled program per batch size, shared
        # with every other command that steps this env at that size (a compile costs minutes on a CPU).
        got = list(demo_episodes(task, episodes + val_episodes, seed + 1000 * i, image_size, batch_size,
                                 progress=progress))
        splits["train"] += got[:episodes]
        splits["val"] += got[episodes:]
    if not val_episodes:
        del splits["val"]
    for eps in splits.values():  # ids numbered per split, across tasks: unique within each
        for i, ep in enumerate(eps):
            ep["episode_metadata"]["episode_id"] = np.int32(i)
    # All four Bridge views, as loaders that ask for a secondary camera expect; only image_0 is rendered.
    return write_rlds(out, splits, bridge_features((image_size, image_size), image_keys=BRIDGE_VIEWS))
