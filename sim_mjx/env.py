"""Batched, pure WidowX task env on MJX: reset / step / success / observation.

    env = Env(EnvConfig(task="put_carrot_on_plate"))
    state = env.jit.reset(jax.random.key(0), 16)   # batch of 16 (physics_jit: see its docstring)
    state = env.jit.step(state, actions)           # actions [16, 7]
    env.observation(state)  # [16, 7] EEF x, y, z, roll, pitch, yaw, gripper
    env.success(state)      # bool [16], judged on the state it is given (the episode's last)

Every function is a pure function of its inputs (the compiled model is a constant), vmapped over the
batch; `reset` is deterministic for a key, `step` has no randomness at all.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from sim_mjx.mjx_import import mjx

from sim_mjx import control, scene
from sim_mjx import render as render_lib
from sim_mjx import tasks as tasks_lib

HOME_EE_POS = (0.20, 0.0, 0.15)
# Joint-space guess for the home IK: the gripper pitched straight down, elbow up.
_HOME_GUESS = (0.0, -0.2, 0.4, 0.0, 1.37, 0.0)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Settings of one env. control_hz is Bridge's 5 Hz; substeps = 1 / (control_hz * timestep)."""

    task: str = "put_carrot_on_plate"
    control_hz: float = 5.0
    ik_iters: int = 4
    ik_damping: float = 0.02
    max_episode_steps: int = 40
    image_size: int = 64
    # Fraction of a control step over which the joint targets ramp from old to new: a ramp instead of
    # a jump keeps the servos from slamming, which would shake a grasped object loose.
    ramp_fraction: float = 0.5

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * scene.TIMESTEP)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvState:
    """Batched env state; every leaf has a leading batch axis B.

    data: MJX physics state. target_pos [B, 3] / target_mat [B, 3, 3]: commanded EEF pose (base frame).
    q_cmd [B, 6]: arm joint targets from IK. grip_cmd [B]: last gripper command in [0, 1].
    t [B] int32: control steps taken.
    """

    data: mjx.Data
    target_pos: jax.Array
    target_mat: jax.Array
    q_cmd: jax.Array
    grip_cmd: jax.Array
    t: jax.Array


def physics_jit(fn: Callable, **jit_kwargs) -> Callable:
    """`jax.jit` for a function that steps MJX physics.

    On the CPU, jaxlib < 0.11 generates loop fusions (XLA's MLIR fusion emitter) that recompute each
    shared subexpression once per use: exponential in the depth of MJX's quaternion-product chains in
    forward kinematics. A batch of 16 envs ran 638 physics steps/s with it and 16,498 without it
    (BENCHMARKS.md, "MJX on the CPU"). It is turned off for physics only, because the ray-caster runs
    1.6x slower without it. JAX 0.11 fixed the emitter and dropped the option (passing it there is an
    error), and GPUs never used it."""
    return jax.jit(fn, compiler_options=_physics_compiler_options(), **jit_kwargs)


@functools.lru_cache(maxsize=None)
def _physics_compiler_options() -> dict | None:
    if jax.default_backend() == "cpu" and jax.__version_info__ < (0, 11):
        return {"xla_cpu_use_fusion_emitters": False}
    return None


class JittedEnv(NamedTuple):
    reset: Callable[[jax.Array, int], EnvState]
    step: Callable[[EnvState, jax.Array], EnvState]
    observation: Callable[[EnvState], jax.Array]
    success: Callable[[EnvState], jax.Array]
    render: Callable[[EnvState], jax.Array]


class Env:
    """One task's batched env. Construction compiles the MJCF and solves the home pose on CPU."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.task: tasks_lib.Task = tasks_lib.get_task(config.task)
        self.mj_model = scene.build_model(self.task.name)
        self.model = mjx.put_model(self.mj_model)
        self.idx = control.ArmIndex.of(self.mj_model)
        m = self.mj_model
        self._src_body = m.body(self.task.source.name).id
        self._tgt_body = m.body(self.task.target.name).id
        self._tgt_mocap = int(m.body_mocapid[self._tgt_body])
        src_jnt = m.joint(f"{self.task.source.name}_joint").id
        self._src_qpos = int(m.jnt_qposadr[src_jnt])
        self._src_dof = int(m.jnt_dofadr[src_jnt])
        self._pad_geoms = np.array([m.geom(f"{side}_pad").id for side in ("left", "right")])
        self._src_geoms = np.array([m.geom(p.name).id for p in self.task.source.parts])
        self.home_q = control.solve_ik_cpu(m, HOME_EE_POS, np.eye(3), _HOME_GUESS)
        self._data0 = mjx.make_data(self.model)

    @functools.cached_property
    def jit(self) -> "JittedEnv":
        """This env's functions under jax.jit (reset and step under `physics_jit`), compiled once per env
        and shared by every caller."""
        return JittedEnv(physics_jit(self.reset, static_argnums=1), physics_jit(self.step),
                         jax.jit(self.observation), jax.jit(self.success), jax.jit(self.render))

    @functools.cached_property
    def render_spec(self) -> render_lib.RenderSpec:
        """The ray-caster's constants for the primary camera at `config.image_size` (built once)."""
        size = self.config.image_size
        return render_lib.make_spec(self.mj_model, scene.CAMERA_NAME, size, size)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    # ---- reset -----------------------------------------------------------------------------------

    def _reset_one(self, rng: jax.Array) -> EnvState:
        task, idx = self.task, self.idx
        k_mirror, k_src, k_yaw, k_tgt = jax.random.split(rng, 4)
        lo, hi = np.array(task.source_xy).T
        src_xy = jax.random.uniform(k_src, (2,), minval=lo, maxval=hi)
        lo, hi = np.array(task.target_xy).T
        tgt_xy = jax.random.uniform(k_tgt, (2,), minval=lo, maxval=hi)
        # Mirror the layout in y half the time so the source appears on either side of the target.
        flip = jnp.where(jax.random.bernoulli(k_mirror), -1.0, 1.0)
        src_xy, tgt_xy = src_xy.at[1].multiply(flip), tgt_xy.at[1].multiply(flip)
        yaw = jax.random.uniform(k_yaw, (), minval=task.source_yaw[0], maxval=task.source_yaw[1])
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])

        d = self._data0
        qpos = d.qpos.at[idx.qpos].set(self.home_q)
        qpos = qpos.at[idx.finger_qpos].set(scene.FINGER_OPEN)
        src_pos = jnp.concatenate([src_xy, jnp.array([task.source.rest_z])])
        qpos = qpos.at[self._src_qpos:self._src_qpos + 7].set(jnp.concatenate([src_pos, quat]))
        mocap_pos = d.mocap_pos.at[self._tgt_mocap].set(jnp.concatenate([tgt_xy, jnp.zeros(1)]))
        ctrl = jnp.concatenate([jnp.asarray(self.home_q), jnp.array([scene.FINGER_OPEN])])
        d = d.replace(qpos=qpos, mocap_pos=mocap_pos, ctrl=ctrl)
        # Kinematics (and camera poses, for the first image) is all a reset needs: velocities are
        # zero and the first step runs the full forward.
        d = mjx.camlight(self.model, mjx.kinematics(self.model, d))
        pos, mat = control.ee_pose(self.model, d, idx)
        return EnvState(d, pos, mat, jnp.asarray(self.home_q, jnp.float32), jnp.ones(()),
                        jnp.zeros((), jnp.int32))

    def reset(self, rng: jax.Array, batch_size: int) -> EnvState:
        """Fresh episodes. rng: a PRNG key; batch_size static. Returns an EnvState with B = batch_size."""
        return jax.vmap(self._reset_one)(jax.random.split(rng, batch_size))

    # ---- step ------------------------------------------------------------------------------------

    def _step_one(self, s: EnvState, action: jax.Array) -> EnvState:
        cfg, m, idx = self.config, self.model, self.idx
        pos, mat = control.apply_action(s.target_pos, s.target_mat, action)
        q_new = control.ik(m, s.data, idx, s.q_cmd, pos, mat, cfg.ik_iters, cfg.ik_damping)
        g = jnp.clip(action[6], 0.0, 1.0)
        fingers = control.finger_target(g)
        ramp_steps = max(1, int(cfg.substeps * cfg.ramp_fraction))

        def substep(i, d):
            frac = jnp.minimum(1.0, (i + 1) / ramp_steps)
            q = s.q_cmd + frac * (q_new - s.q_cmd)
            return mjx.step(m, d.replace(ctrl=jnp.concatenate([q, fingers[None]])))

        # As after MuJoCo's mj_step, positions (xpos, sites, cameras) are those computed before the
        # last substep's integration, 5 ms behind qpos (about 0.5 mm while the arm moves). Refreshing
        # them here (mjx.kinematics + camlight) measured 61-76 ms per 8-env step against 41, and 10 s more
        # compile, on the 2-core CPU, for a lag well below a token bin: left as MuJoCo has it.
        d = jax.lax.fori_loop(0, cfg.substeps, substep, s.data)
        return EnvState(d, pos, mat, q_new, g, s.t + 1)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One 5 Hz control step for every env. action: [B, 7] Bridge actions. Returns the new state."""
        return jax.vmap(self._step_one)(state, action)

    # ---- read-outs -------------------------------------------------------------------------------

    def observation(self, state: EnvState) -> jax.Array:
        """[B, 7] EEF state (x, y, z, roll, pitch, yaw, gripper opening in [0, 1]), Bridge layout."""
        def one(d):
            pos, mat = control.ee_pose(self.model, d, self.idx)
            return jnp.concatenate([pos, control.mat_to_euler(mat), control.gripper_opening(d, self.idx)[None]])
        return jax.vmap(one)(state.data)

    def observe(self, state: EnvState) -> dict:
        """Bridge-style observation: {"image": uint8 [B, H, W, 3], "state": [B, 7], "instruction": str}."""
        return {"image": self.jit.render(state), "state": self.jit.observation(state), "instruction": self.instruction}

    def source_pose(self, state: EnvState):
        """Source object position [B, 3] and rotation [B, 3, 3]."""
        return state.data.xpos[:, self._src_body], state.data.xmat[:, self._src_body]

    def target_pos(self, state: EnvState) -> jax.Array:
        """Target fixture position [B, 3] (its base on the table)."""
        return state.data.xpos[:, self._tgt_body]

    def success(self, state: EnvState) -> jax.Array:
        """bool [B]: SIMPLER's success rule on this state (call it on the episode's last state)."""
        d = state.data
        src_vel = d.qvel[:, self._src_dof:self._src_dof + 3]
        return tasks_lib.is_success(self.task, d.xpos[:, self._src_body], src_vel,
                                    d.xpos[:, self._tgt_body], ~self.held(state))

    def held(self, state: EnvState) -> jax.Array:
        """bool [B]: a finger pad touches the source (contacts from the state's last forward pass)."""
        c = state.data._impl.contact  # MJX's own accessor: `Data.contact` is deprecated
        return tasks_lib.pads_touch_source(c.geom1, c.geom2, c.dist, self._pad_geoms, self._src_geoms)

    def render(self, state: EnvState) -> jax.Array:
        """images uint8 `[B, H, W, 3]` from the "primary" camera, by the JAX ray-caster."""
        return render_lib.render_data(self.render_spec, state.data)[0]


def make_env(task: str, **overrides) -> Env:
    """Cached Env per resolved config, so tests and scripts share compiled models (overrides equal
    to the defaults hit the same cache entry)."""
    return _env_for(EnvConfig(task=task, **overrides))


@functools.lru_cache(maxsize=None)
def _env_for(config: EnvConfig) -> Env:
    return Env(config)
