"""sim_mjx scene, controller and env: shapes, determinism, IK accuracy, physics-only grasping.

MJX compiles slowly on CPU, so every env test here shares one env, one batch size (B = 4) and
therefore one compiled reset and step (`make_env` and `Env.jit` cache them; the expert tests reuse
them for the same task). References are independent: CPU MuJoCo forward kinematics, the published
WidowX 250 S geometry, hand-made states for the success rule.
"""

import math
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sim_mjx import control, env as env_lib, scene, tasks

TASK = "put_carrot_on_plate"
B = 4


@pytest.fixture(scope="module")
def env():
    return env_lib.make_env(TASK)


@pytest.fixture(scope="module")
def state0(env):
    return env.jit.reset(jax.random.key(0), B)


def _cpu_ee(m, q):
    """EEF site pose from CPU MuJoCo forward kinematics at arm joint angles q [6]."""
    d = mujoco.MjData(m)
    d.qpos[control.ArmIndex.of(m).qpos] = q
    mujoco.mj_kinematics(m, d)
    sid = m.site(scene.EE_SITE).id
    return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()


# ---- scene ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", tasks.TASK_NAMES)
def test_scene_is_mjx_ready_with_primitive_collisions(task):
    m = scene.build_model(task)
    mjx.put_model(m)  # raises for collision pairs MJX's JAX backend lacks
    primitives = {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE,
                  mujoco.mjtGeom.mjGEOM_CAPSULE}
    assert {int(t) for t in m.geom_type} <= {int(t) for t in primitives}
    # Contacts come from explicit pairs only: source vs table, target parts and the two finger pads.
    assert not (m.geom_contype | m.geom_conaffinity).any()
    src = tasks.get_task(task).source.parts[0].name
    paired = {m.geom(g).name for g in np.concatenate([m.pair_geom1, m.pair_geom2])}
    assert {"table", "left_pad", "right_pad", src} <= paired
    assert not paired & {f"{j}_link" for j in scene.ARM_JOINT_NAMES}
    assert m.npair <= 8
    assert m.camera(scene.CAMERA_NAME).id >= 0
    # Objects move by physics only: the one equality couples the fingers, the source is a free body.
    assert list(m.eq_type) == [mujoco.mjtEq.mjEQ_JOINT]
    assert m.body_mocapid[m.body(tasks.get_task(task).source.name).id] == -1


def test_arm_matches_published_wx250s_geometry():
    m = scene.build_model(TASK)
    # Zero pose: the ee_gripper point of the WidowX 250 S home configuration (Interbotix's M matrix).
    pos, mat = _cpu_ee(m, np.zeros(6))
    np.testing.assert_allclose(pos, [0.458325, 0.0, 0.36065], atol=1e-6)
    # At zero the gripper points forward; our EE frame is turned so top-down is the identity.
    np.testing.assert_allclose(mat @ np.array([0, 0, -1.0]), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(m.actuator_ctrlrange[:6, 0], np.radians([-180, -108, -123, -180, -100, -180]),
                               atol=2e-4)
    np.testing.assert_allclose(m.actuator_ctrlrange[:6, 1], np.radians([180, 114, 92, 180, 123, 180]),
                               atol=2e-4)


# ---- pure helpers --------------------------------------------------------------------------------


def test_euler_roundtrip_and_orientation_error():
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-math.pi, -1.4, -math.pi], [math.pi, 1.4, math.pi], size=(64, 3))
    mat = control.euler_to_mat(jnp.asarray(rpy))
    np.testing.assert_allclose(control.mat_to_euler(mat), rpy, atol=1e-5)
    # Rz(yaw) built by hand, and orientation_error recovers an axis-angle exactly.
    y = 0.7
    np.testing.assert_allclose(control.euler_to_mat(jnp.array([0, 0, y])),
                               [[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]],
                               atol=1e-6)
    err = control.orientation_error(control.euler_to_mat(jnp.array([0.0, 2.5, 0.0])), jnp.eye(3))
    np.testing.assert_allclose(err, [0.0, 2.5, 0.0], atol=1e-5)


def _placed_then_gripped(task_name, fingers):
    """CPU MuJoCo: the source set down on its target, the gripper around it closed, then `fingers`
    ("closed": kept shut, "opened": opened again). Returns is_success and whether a pad touches it."""
    task = tasks.get_task(task_name)
    m = scene.build_model(task_name)
    d = mujoco.MjData(m)
    idx = control.ArmIndex.of(m)
    src_jnt = m.joint(f"{task.source.name}_joint").id
    qadr, vadr = m.jnt_qposadr[src_jnt], m.jnt_dofadr[src_jnt]
    xy = np.array([0.30, -0.12])
    d.mocap_pos[m.body_mocapid[m.body(task.target.name).id]] = [*xy, 0.0]
    z = task.target.support_z + task.source.rest_z
    d.qpos[qadr:qadr + 7] = [*xy, z, 1, 0, 0, 0]
    q = control.solve_ik_cpu(m, [*xy, z + 0.004], np.eye(3), env_lib._HOME_GUESS)
    d.qpos[idx.qpos] = d.ctrl[:6] = q
    d.qpos[idx.finger_qpos] = d.ctrl[6] = scene.FINGER_OPEN
    mujoco.mj_forward(m, d)
    for g in ([0.0] if fingers == "closed" else [0.0, 1.0]):
        d.ctrl[6] = float(control.finger_target(jnp.float32(g)))
        for _ in range(400):
            mujoco.mj_step(m, d)
    c = d.contact
    pads = [m.geom(f"{side}_pad").id for side in ("left", "right")]
    held = bool(tasks.pads_touch_source(c.geom1, c.geom2, c.dist, pads,
                                        [m.geom(p.name).id for p in task.source.parts]))
    ok = tasks.is_success(task, d.xpos[m.body(task.source.name).id][None], d.qvel[vadr:vadr + 3][None],
                          d.xpos[m.body(task.target.name).id][None], np.array([not held]))
    return bool(ok[0]), held


@pytest.mark.parametrize("task", ["put_eggplant_in_basket", "stack_green_block_on_yellow_block"])
def test_holding_the_source_on_its_target_is_not_success(task):
    # Closed fingers stop on the eggplant at 0.6 of their full opening, so an opening threshold
    # called this a success; the contact between pad and source does not.
    assert _placed_then_gripped(task, "closed") == (False, True)
    assert _placed_then_gripped(task, "opened") == (True, False)


def test_success_rule():
    task = tasks.get_task(TASK)
    tgt = jnp.array([[0.3, -0.1, 0.0]] * 5)
    rest_z = task.target.support_z + task.source.rest_z
    src = jnp.array([[0.31, -0.12, rest_z],  # on the plate
                     [0.30, 0.00, rest_z],  # beside it
                     [0.30, -0.10, 0.10],  # above it (held)
                     [0.30, -0.10, rest_z],  # on it, but still moving
                     [0.30, -0.10, rest_z]])  # on it, still held
    vel = jnp.zeros((5, 3)).at[3, 0].set(0.2)
    released = jnp.array([True, True, True, True, False])
    assert tasks.is_success(task, src, vel, tgt, released).tolist() == [True, False, False, False, False]


def test_success_rule_tells_the_towel_from_the_table_beside_it():
    # The towel is 4 mm thick and the xy margin reaches 1 cm past its edge: a spoon lying on the table
    # 8 mm outside the edge is within both the footprint + margin and the 1.5 cm height tolerance.
    task = tasks.get_task("put_spoon_on_towel")
    tgt = jnp.array([[0.3, -0.1, 0.0]] * 2)
    on_towel, on_table = task.target.support_z + task.source.rest_z, task.source.rest_z
    src = jnp.array([[0.3 + 0.055, -0.1, on_towel], [0.3 + 0.068, -0.1, on_table]])
    assert tasks.is_success(task, src, jnp.zeros((2, 3)), tgt, jnp.ones(2, bool)).tolist() == [True, False]


# ---- env -----------------------------------------------------------------------------------------


def test_reset_shapes_ranges_and_determinism(env, state0):
    obs = env.jit.observation(state0)
    assert obs.shape == (B, 7) and state0.q_cmd.shape == (B, 6) and state0.t.shape == (B,)
    np.testing.assert_allclose(obs[:, :3], np.tile(env_lib.HOME_EE_POS, (B, 1)), atol=1e-4)
    np.testing.assert_allclose(obs[:, 3:6], 0.0, atol=1e-4)
    np.testing.assert_allclose(obs[:, 6], 1.0, atol=1e-4)
    again = env.jit.reset(jax.random.key(0), B)
    np.testing.assert_array_equal(again.data.qpos, state0.data.qpos)
    np.testing.assert_array_equal(again.data.mocap_pos, state0.data.mocap_pos)
    other = env.jit.reset(jax.random.key(1), B)
    assert not np.allclose(other.data.qpos, state0.data.qpos)
    # Initial poses respect the task's ranges (|y| because layouts are mirrored half the time).
    task = env.task
    src, _ = env.source_pose(state0)
    tgt = env.target_pos(state0)
    for pos, (xr, yr) in ((src, task.source_xy), (tgt, task.target_xy)):
        assert np.all((pos[:, 0] >= xr[0]) & (pos[:, 0] <= xr[1]))
        ay = np.abs(pos[:, 1])
        assert np.all((ay >= min(map(abs, yr)) - 1e-6) & (ay <= max(map(abs, yr)) + 1e-6))
    np.testing.assert_allclose(src[:, 2], task.source.rest_z, atol=1e-6)
    assert env.instruction == "put carrot on plate"


def test_step_shapes_and_determinism(env, state0):
    action = jnp.tile(jnp.array([0.01, -0.01, -0.02, 0.0, 0.0, 0.1, 1.0]), (B, 1))
    s1 = env.jit.step(state0, action)
    s2 = env.jit.step(state0, action)
    np.testing.assert_array_equal(s1.data.qpos, s2.data.qpos)
    assert s1.data.qpos.shape == state0.data.qpos.shape
    assert s1.t.tolist() == [1] * B
    np.testing.assert_allclose(s1.target_pos - state0.target_pos,
                               np.tile([0.01, -0.01, -0.02], (B, 1)), atol=1e-6)
    assert env.jit.success(s1).shape == (B,)


def test_physics_compiler_options():
    want = {"xla_cpu_use_fusion_emitters": False} if (jax.default_backend() == "cpu"
                                                        and jax.__version_info__ < (0, 11)) else None
    assert env_lib._physics_compiler_options() == want


@pytest.mark.skipif(os.environ.get("RMJAX_SLOW_TESTS") != "1",
                    reason="set RMJAX_SLOW_TESTS=1: compiling the default program takes 1.5-2 min here")
def test_physics_jit_agrees_with_the_default_compile(env, state0):
    """`Env.jit` compiles physics with XLA's CPU fusion emitter off where it is slow (jaxlib < 0.11);
    that changes code generation only, so one control step (40 substeps, contacts included) must
    match plain `jax.jit` to float32 rounding (velocities after contacts to 5e-4: the two programs
    also differ in LLVM's optimization level, see below)."""
    action = jnp.tile(jnp.array([0.02, 0.01, -0.03, 0.0, 0.05, -0.1, 0.0]), (B, 1))
    # The default compile at LLVM -O2 as in production: the suite's -O0 (tests/conftest.py) makes
    # this one program, with the fusion emitter on, 4x slower to compile, not faster.
    default = jax.jit(env.step, compiler_options={"xla_backend_optimization_level": 2})(state0, action)
    ours = env.jit.step(state0, action)
    np.testing.assert_allclose(ours.data.qpos, default.data.qpos, atol=2e-5)
    np.testing.assert_allclose(ours.data.qvel, default.data.qvel, atol=5e-4)
    np.testing.assert_allclose(ours.data.xpos, default.data.xpos, atol=2e-5)
    np.testing.assert_allclose(ours.q_cmd, default.q_cmd, atol=1e-6)  # IK, also kinematics


def _drive_to(env, state, pos, yaw, steps):
    """Feeds actions that move the EEF target to pos [B, 3], yaw [B] (clipped per step by the env)."""
    for _ in range(steps):
        rpy = control.mat_to_euler(state.target_mat)
        dyaw = (yaw - rpy[:, 2] + np.pi) % (2 * np.pi) - np.pi
        action = jnp.concatenate([pos - state.target_pos, -rpy[:, :2], dyaw[:, None],
                                  jnp.ones((B, 1))], axis=1)
        state = env.jit.step(state, action)
    return state


def test_ik_reaches_targets_within_2mm(env, state0):
    goal = np.array([[0.30, 0.10, 0.05], [0.25, -0.12, 0.10], [0.38, 0.02, 0.03], [0.22, 0.05, 0.18]])
    yaw = np.array([0.3, -0.6, 1.0, 0.0])
    state = _drive_to(env, state0, jnp.asarray(goal), jnp.asarray(yaw), steps=8)
    np.testing.assert_allclose(state.target_pos, goal, atol=1e-6)
    m = env.mj_model
    obs = np.asarray(env.jit.observation(state))
    for i in range(B):
        # The IK joint targets reach the target pose, by CPU MuJoCo forward kinematics...
        pos, mat = _cpu_ee(m, np.asarray(state.q_cmd[i]))
        assert np.linalg.norm(pos - goal[i]) < 2e-3
        want = np.asarray(control.euler_to_mat(jnp.array([0.0, 0.0, yaw[i]])))
        assert np.linalg.norm(np.asarray(control.orientation_error(jnp.asarray(want), jnp.asarray(mat)))) < 0.01
        # ...and the simulated arm gets there: observation = CPU FK of the physical joint angles.
        q_phys = np.asarray(state.data.qpos[i])[env.idx.qpos]
        pos_phys, _ = _cpu_ee(m, q_phys)
        np.testing.assert_allclose(obs[i, :3], pos_phys, atol=1e-4)
        assert np.linalg.norm(pos_phys - goal[i]) < 2e-3


def test_grasp_is_physical_open_fingers_lift_nothing(env, state0):
    """Envs 0, 1 close on the carrot and lift it; envs 2, 3 do the same with open fingers."""
    src0, mat0 = env.source_pose(state0)
    yaw = np.arctan2(mat0[:, 1, 0], mat0[:, 0, 0])
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2  # capsule: any yaw mod pi grasps it
    grasp = np.asarray(src0).copy()
    grasp[:, 2] += 0.004
    close = np.array([0.0, 0.0, 1.0, 1.0])
    state = _drive_to(env, state0, jnp.asarray(grasp + [0, 0, 0.07]), jnp.asarray(yaw), steps=6)
    state = _drive_to(env, state, jnp.asarray(grasp), jnp.asarray(yaw), steps=4)
    for _ in range(3):
        state = env.jit.step(state, jnp.zeros((B, 7)).at[:, 6].set(close))
    lift = grasp.copy()
    lift[:, 2] = 0.12
    for _ in range(5):
        action = jnp.concatenate([jnp.asarray(lift) - state.target_pos, jnp.zeros((B, 3)),
                                  jnp.asarray(close)[:, None]], axis=1)
        state = env.jit.step(state, action)
    src, _ = env.source_pose(state)
    src = np.asarray(src)
    assert np.all(src[:2, 2] > 0.08), src  # held by friction, lifted with the gripper
    np.testing.assert_allclose(src[2:, 2], env.task.source.rest_z, atol=3e-3)  # left on the table
    assert np.all(np.linalg.norm(src[2:, :2] - np.asarray(src0)[2:, :2], axis=1) < 0.01)
    # MJX's contacts tell the held carrots from the ones left behind (the success rule's "let go").
    assert np.asarray(env.held(state)).tolist() == [True, True, False, False]
