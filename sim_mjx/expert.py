"""Scripted experts: waypoint state machines that emit 7-dim Bridge actions, batched and jit-able.

Phases: approach (hover over the source, turn to its grasp yaw) -> descend -> close -> lift -> carry
(over the target, turn to the task's place yaw) -> lower -> release -> retreat. Each action is a
clipped proportional step from the commanded EEF pose to the phase's waypoint, plus seeded noise:
per-episode offsets of the grasp and place points and small per-step jitter. Phases advance when the
measured EEF is close to the waypoint (so the physical arm, not just the command, has arrived) or
when a phase's time runs out, so no episode deadlocks.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from sim_mjx import control
from sim_mjx import env as env_lib

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)
PHASE_NAMES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")
# Steps a phase may last at most (5 Hz); CLOSE and RELEASE always last exactly this long.
PHASE_STEPS = np.array([10, 6, 3, 6, 12, 6, 2, 40])
MAX_STEP = 0.03  # [m] per action, about Bridge's 99th percentile of |dx|, |dy|, |dz|
MAX_DYAW = 0.2  # [rad] per action, Bridge's 99th percentile of |dyaw|
HOVER = 0.07  # [m] above the grasp / place point
LIFT_Z = 0.12
# The EEF point sits this far above the source centre at grasp: the pads then cover the centre.
GRASP_ABOVE_CENTER = 0.004


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Noise of the expert (all std devs / half-ranges, metres)."""

    grasp_offset: float = 0.004  # uniform half-range along the source's long axis
    place_offset: float = 0.012  # uniform half-range of the place point around the target centre
    step_noise: float = 0.001  # gaussian per-step jitter on dx, dy, dz
    yaw_noise: float = 0.005  # gaussian per-step jitter on dyaw


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExpertState:
    """phase, count: [B] int32 (phase and steps spent in it); offsets [B, 2]; key: [B] PRNG keys."""

    phase: jax.Array
    count: jax.Array
    grasp_offset: jax.Array
    place_offset: jax.Array
    key: jax.Array


def _wrap(angle, period):
    """Wraps to (-period/2, period/2]."""
    return angle - period * jnp.round(angle / period)


def _yaw(mat):
    return jnp.arctan2(mat[..., 1, 0], mat[..., 0, 0])


def init(env: env_lib.Env, key: jax.Array, batch_size: int,
         config: ExpertConfig = ExpertConfig()) -> ExpertState:
    """Draws each episode's noise. Use a key independent of the env's reset key."""
    k_g, k_p, k_s = jax.random.split(key, 3)
    # Place offsets are capped by the target's footprint so a noisy place still lands on it.
    half = np.array(env.task.target.half_extent_xy)
    place_half = np.minimum(config.place_offset, 0.35 * half)
    grasp = jax.random.uniform(k_g, (batch_size, 1), minval=-1.0, maxval=1.0) * config.grasp_offset
    place = jax.random.uniform(k_p, (batch_size, 2), minval=-1.0, maxval=1.0) * place_half
    return ExpertState(jnp.zeros(batch_size, jnp.int32), jnp.zeros(batch_size, jnp.int32),
                       jnp.concatenate([grasp, jnp.zeros_like(grasp)], -1), place,
                       jax.random.split(k_s, batch_size))


def _waypoint(env: env_lib.Env, phase, src_pos, src_mat, tgt_pos, es_one):
    """Waypoint position [3], yaw and gripper command of one env in `phase`."""
    task = env.task
    src_yaw = _yaw(src_mat)
    axis = jnp.stack([jnp.cos(src_yaw), jnp.sin(src_yaw)])
    grasp_xy = src_pos[:2] + axis * es_one.grasp_offset[0]
    grasp_z = jnp.maximum(src_pos[2] + GRASP_ABOVE_CENTER, control.WORKSPACE_LOW[2])
    grasp_yaw = _wrap(src_yaw, task.grasp_period)
    place_xy = tgt_pos[:2] + es_one.place_offset
    # Release height: the source's resting centre on the support, or just above a container's rim.
    rest = tgt_pos[2] + task.target.support_z + task.source.rest_z + GRASP_ABOVE_CENTER + 0.004
    place_z = jnp.maximum(rest, tgt_pos[2] + task.target.wall_top_z + task.source.rest_z + 0.02)
    carry_yaw = grasp_yaw if task.place_yaw is None else jnp.asarray(task.place_yaw, jnp.float32)
    xy = jnp.where(phase <= LIFT, grasp_xy, place_xy)
    z = jnp.select(
        [phase == APPROACH, phase <= CLOSE, phase == LIFT, phase == CARRY, phase <= RELEASE],
        [grasp_z + HOVER, grasp_z, LIFT_Z, jnp.maximum(LIFT_Z, place_z + HOVER), place_z],
        LIFT_Z + 0.03)
    yaw = jnp.where(phase <= LIFT, grasp_yaw, carry_yaw)
    grip = jnp.where((phase >= CLOSE) & (phase <= LOWER), 0.0, 1.0)
    return jnp.concatenate([xy, z[None]]), yaw, grip


def _act_one(env: env_lib.Env, config: ExpertConfig, es, target_pos, target_mat, ee_obs, src_pos,
             src_mat, tgt_pos):
    phase = es.phase
    goal, yaw_goal, grip = _waypoint(env, phase, src_pos, src_mat, tgt_pos, es)
    rpy = control.mat_to_euler(target_mat)
    dpos = goal - target_pos
    dpos = dpos * jnp.minimum(1.0, MAX_STEP / (jnp.linalg.norm(dpos) + 1e-9))
    dyaw = jnp.clip(_wrap(yaw_goal - rpy[2], 2 * math.pi), -MAX_DYAW, MAX_DYAW)
    key, k1, k2 = jax.random.split(es.key, 3)
    # Jitter only while travelling: near the object the expert is precise, as a teleoperator is.
    travel = (phase == APPROACH) | (phase == LIFT) | (phase == CARRY) | (phase == RETREAT)
    dpos = dpos + jnp.where(travel, config.step_noise, 0.0) * jax.random.normal(k1, (3,))
    dyaw = dyaw + config.yaw_noise * jax.random.normal(k2, ())
    # Roll and pitch are held at zero (top-down grasps), correcting any drift.
    drot = jnp.stack([-rpy[0], -rpy[1], dyaw])
    action = jnp.concatenate([dpos, drot, grip[None]])

    # Advance when the measured EEF is at the waypoint (and turned), or the phase timed out.
    pos_tol = jnp.where((phase == DESCEND) | (phase == LOWER), 0.004, 0.008)
    arrived = (jnp.linalg.norm(ee_obs[:3] - goal) < pos_tol) & (
        jnp.abs(_wrap(yaw_goal - ee_obs[5], 2 * math.pi)) < 0.08)
    timed = es.count + 1 >= jnp.asarray(PHASE_STEPS)[phase]
    waits = (phase == CLOSE) | (phase == RELEASE)
    advance = jnp.where(waits, timed, arrived | timed) & (phase < RETREAT)
    new = ExpertState(jnp.where(advance, phase + 1, phase), jnp.where(advance, 0, es.count + 1),
                      es.grasp_offset, es.place_offset, key)
    return action, new


def act(env: env_lib.Env, es: ExpertState, state: env_lib.EnvState,
        config: ExpertConfig = ExpertConfig()):
    """Expert actions [B, 7] for `state` and the expert's next state."""
    obs = env.observation(state)
    src_pos, src_mat = env.source_pose(state)
    tgt_pos = env.target_pos(state)
    return jax.vmap(functools.partial(_act_one, env, config))(
        es, state.target_pos, state.target_mat, obs, src_pos, src_mat, tgt_pos)


@functools.lru_cache(maxsize=None)
def jitted(env: env_lib.Env, config: ExpertConfig):
    return (jax.jit(functools.partial(init, env, config=config), static_argnums=1),
            jax.jit(functools.partial(act, env, config=config)))


def run_episodes(env: env_lib.Env, key: jax.Array, batch_size: int, steps: int | None = None,
                 config: ExpertConfig = ExpertConfig()):
    """Runs `batch_size` expert episodes of `steps` control steps (default: the env's horizon).

    Returns (final EnvState, actions [T, B, 7], observations [T, B, 7] seen before each action,
    success bool [B]). The loop is Python over jitted reset/step/act, which share their compiled code
    with every other caller of the same env (a lax.scan would compile the physics a second time).
    """
    expert_init, expert_act = jitted(env, config)
    k_env, k_exp = jax.random.split(key)
    state = env.jit.reset(k_env, batch_size)
    es = expert_init(k_exp, batch_size)
    actions, observations = [], []
    for _ in range(steps or env.config.max_episode_steps):
        observations.append(env.jit.observation(state))
        action, es = expert_act(es, state)
        actions.append(action)
        state = env.jit.step(state, action)
    return state, jnp.stack(actions), jnp.stack(observations), env.jit.success(state)


def measure_success(task: str, episodes: int, batch_size: int, seed: int = 0) -> float:
    """Expert success rate over `episodes` episodes run `batch_size` at a time (prints progress)."""
    import time  # pylint: disable=g-import-not-at-top
    env = env_lib.make_env(task)
    wins, done, start = 0, 0, time.time()
    for i, lo in enumerate(range(0, episodes, batch_size)):
        n = min(batch_size, episodes - lo)
        # A short last batch runs at full size and keeps n: another size would compile again (minutes).
        _, _, _, success = run_episodes(env, jax.random.fold_in(jax.random.key(seed), i), batch_size)
        wins, done = wins + int(np.asarray(success)[:n].sum()), done + n
        print(f"{task}: {wins}/{done} successes ({time.time() - start:.0f} s)", flush=True)
    return wins / done


def main(argv=None):
    """`python -m sim_mjx.expert --task all --episodes 256`: prints each task's expert success rate."""
    import argparse  # pylint: disable=g-import-not-at-top
    from sim_mjx import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--task", default="all", help="a task name, or 'all'")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    names = tasks_lib.TASK_NAMES if args.task == "all" else (args.task,)
    rates = {n: measure_success(n, args.episodes, args.batch_size, args.seed) for n in names}
    for n, r in rates.items():
        print(f"{n}: {100 * r:.1f}% of {args.episodes} episodes (seed {args.seed})")


if __name__ == "__main__":
    main()
