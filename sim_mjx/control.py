"""Bridge action interface: 7-dim delta actions -> EEF target pose -> IK joint targets.

An action is `[dx, dy, dz, droll, dpitch, dyaw, g]` at 5 Hz (Bridge V2). The translation moves the
EEF target in the base frame; the rotation delta is applied in the base frame too
(`R_target <- R(droll, dpitch, dyaw) @ R_target`); `g` (1 open, 0 closed) sets the finger target.
Damped least squares on MJX site Jacobians turns the target pose into arm joint targets, warm-started
from the previous joint targets, so a few iterations per control step suffice.

Euler convention everywhere here: `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)` (extrinsic x-y-z).
All functions act on one env; `env` vmaps them over the batch.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from sim_mjx.mjx_import import mjx

from sim_mjx import scene

# EEF target workspace in the base frame; z_min keeps the finger tips above the table.
WORKSPACE_LOW = np.array([0.10, -0.30, scene.PAD_TIP_BEYOND_EE + 0.001])
WORKSPACE_HIGH = np.array([0.50, 0.30, 0.35])
# Largest delta one action may apply (a few times Bridge's 1st/99th percentiles).
MAX_DPOS, MAX_DROT = 0.05, 0.5


@dataclasses.dataclass(frozen=True)
class ArmIndex:
    """Static indices of the arm in a compiled model (python ints / numpy, safe inside jit)."""

    joint: np.ndarray  # [6] joint ids of the arm joints
    qpos: np.ndarray  # [6] qpos addresses of the arm joints
    dof: np.ndarray  # [6] dof addresses of the arm joints
    finger_qpos: np.ndarray  # [2] left, right
    site: int
    site_body: int

    @classmethod
    def of(cls, m: mujoco.MjModel) -> "ArmIndex":
        jids = [m.joint(n).id for n in scene.ARM_JOINT_NAMES]
        fids = [m.joint(n).id for n in ("left_finger", "right_finger")]
        sid = m.site(scene.EE_SITE).id
        return cls(np.array(jids), np.array(m.jnt_qposadr[jids]), np.array(m.jnt_dofadr[jids]),
                   np.array(m.jnt_qposadr[fids]), int(sid), int(m.site_bodyid[sid]))


def euler_to_mat(rpy: jax.Array) -> jax.Array:
    """[..., 3] roll, pitch, yaw -> [..., 3, 3] rotation `Rz @ Ry @ Rx`."""
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    row0 = jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = jnp.stack([-sp, cp * sr, cp * cr], -1)
    return jnp.stack([row0, row1, row2], -2)


def mat_to_euler(mat: jax.Array) -> jax.Array:
    """[..., 3, 3] -> [..., 3] roll, pitch, yaw (inverse of `euler_to_mat`, pitch in [-pi/2, pi/2])."""
    roll = jnp.arctan2(mat[..., 2, 1], mat[..., 2, 2])
    pitch = jnp.arcsin(jnp.clip(-mat[..., 2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(mat[..., 1, 0], mat[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], -1)


def orientation_error(target: jax.Array, mat: jax.Array) -> jax.Array:
    """[3] rotation vector (base frame) that turns `mat` towards `target`, both [3, 3].

    Uses the axis-angle of `target @ mat.T` so large errors (up to pi) are handled exactly.
    """
    rel = target @ mat.T
    axis = jnp.stack([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    cos = jnp.clip((jnp.trace(rel) - 1.0) * 0.5, -1.0, 1.0)
    sin = 0.5 * jnp.linalg.norm(axis)
    angle = jnp.arctan2(sin, cos)
    # angle/sin -> 1 as sin -> 0; the guard keeps gradients and values finite at the identity.
    scale = jnp.where(sin > 1e-6, angle / jnp.maximum(sin, 1e-6), 1.0)
    return 0.5 * axis * scale


def apply_action(target_pos: jax.Array, target_mat: jax.Array, action: jax.Array):
    """Moves the EEF target by one Bridge action. [3], [3, 3], [7] -> ([3], [3, 3])."""
    dpos = jnp.clip(action[:3], -MAX_DPOS, MAX_DPOS)
    drot = jnp.clip(action[3:6], -MAX_DROT, MAX_DROT)
    pos = jnp.clip(target_pos + dpos, WORKSPACE_LOW, WORKSPACE_HIGH)
    mat = euler_to_mat(drot) @ target_mat
    # Re-orthonormalize (SVD-free: one Gram-Schmidt pass) so rounding never accumulates over an episode.
    x = mat[:, 0] / jnp.linalg.norm(mat[:, 0])
    y = mat[:, 1] - jnp.dot(x, mat[:, 1]) * x
    y = y / jnp.linalg.norm(y)
    return pos, jnp.stack([x, y, jnp.cross(x, y)], axis=1)


def ee_pose(m: mjx.Model, d: mjx.Data, idx: ArmIndex):
    """EEF site position [3] and rotation [3, 3] of a data whose kinematics are current."""
    return d.site_xpos[idx.site], d.site_xmat[idx.site]


def site_jacobian(d: mjx.Data, idx: ArmIndex, point: jax.Array) -> jax.Array:
    """[6, 6] geometric Jacobian (rows: linear then angular) of `point` w.r.t. the arm joints.

    Every arm joint is a hinge and the EEF is downstream of all six, so each column is
    `[axis x (point - anchor); axis]` from MJX kinematics' joint axes and anchors: the same numbers
    `mjx.jac` gives, without the com_pos pass it needs (which would double the IK's compile time).
    """
    axis, anchor = d.xaxis[idx.joint], d.xanchor[idx.joint]
    return jnp.concatenate([jnp.cross(axis, point - anchor).T, axis.T])


def ik(m: mjx.Model, d: mjx.Data, idx: ArmIndex, q_init: jax.Array, target_pos: jax.Array,
       target_mat: jax.Array, iters: int, damping: float) -> jax.Array:
    """Damped-least-squares IK. Returns arm joint angles [6] reaching the target pose.

    `d` only supplies the non-arm qpos (irrelevant to the arm's kinematics); each iteration runs MJX
    kinematics at the current guess and takes `dq = J^T (J J^T + damping^2 I)^-1 e` with the 6x6
    Jacobian of the EEF site (`site_jacobian`), clipped per iteration and to the joint ranges.
    """
    low, high = jnp.asarray(scene.JOINT_LOW), jnp.asarray(scene.JOINT_HIGH)

    def body(_, q):
        dk = d.replace(qpos=d.qpos.at[idx.qpos].set(q))
        dk = mjx.kinematics(m, dk)
        pos, mat = ee_pose(m, dk, idx)
        jac = site_jacobian(dk, idx, pos)
        err = jnp.concatenate([target_pos - pos, orientation_error(target_mat, mat)])
        jjt = jac @ jac.T + damping**2 * jnp.eye(6)
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        dq = jnp.clip(dq, -0.5, 0.5)
        return jnp.clip(q + dq, low, high)

    return jax.lax.fori_loop(0, iters, body, q_init)


def finger_target(g: jax.Array) -> jax.Array:
    """Gripper command in [0, 1] (1 open, Bridge) -> finger slide target [m]."""
    g = jnp.clip(g, 0.0, 1.0)
    return scene.FINGER_CLOSED + g * (scene.FINGER_OPEN - scene.FINGER_CLOSED)


def gripper_opening(d: mjx.Data, idx: ArmIndex) -> jax.Array:
    """Measured gripper opening in [0, 1] (1 open), from the left finger's slide position."""
    q = d.qpos[idx.finger_qpos[0]]
    return jnp.clip((q - scene.FINGER_CLOSED) / (scene.FINGER_OPEN - scene.FINGER_CLOSED), 0.0, 1.0)


def solve_ik_cpu(m: mujoco.MjModel, target_pos, target_mat, q_init, iters: int = 200,
                 damping: float = 1e-3) -> np.ndarray:
    """Same DLS IK on CPU MuJoCo (numpy), for home poses and offline checks. Returns [6]."""
    idx = ArmIndex.of(m)
    d = mujoco.MjData(m)
    q = np.array(q_init, float)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[idx.qpos] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jacp, jacr, idx.site)
        jac = np.concatenate([jacp, jacr])[:, idx.dof]
        mat = d.site_xmat[idx.site].reshape(3, 3)
        rel = np.asarray(target_mat) @ mat.T
        axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
        sin = 0.5 * np.linalg.norm(axis)
        angle = np.arctan2(sin, np.clip((np.trace(rel) - 1.0) * 0.5, -1.0, 1.0))
        rot_err = 0.5 * axis * (angle / sin if sin > 1e-6 else 1.0)
        err = np.concatenate([np.asarray(target_pos) - d.site_xpos[idx.site], rot_err])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
        q = np.clip(q + np.clip(dq, -0.5, 0.5), scene.JOINT_LOW, scene.JOINT_HIGH)
    return q
