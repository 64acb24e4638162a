"""The four SIMPLER-style WidowX tasks: objects, instructions, randomization and success rules.

Frames: everything is in the robot base frame (x forward, y left, z up); the table top is z = 0.
Sources are free bodies moved by physics only; targets (plate, basket, towel, yellow block) are
fixtures (mocap bodies) whose pose is drawn per episode and then stays put, which keeps each scene at
one free body (6 dofs) and a handful of contact pairs.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Part:
    """One primitive geom of an object. `size` is MJCF's size for `kind`; `pos` is in the body frame."""

    kind: str  # "box" | "capsule" | "sphere"
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A task object. Capsules lie along the body x axis (the scene rotates MJCF's z-axis capsules).

    rest_z: body-origin height when resting on the table. For targets, `support_z` is the height of
    the surface a source rests on (plate top, basket floor, ...) and `half_extent_xy` its footprint used
    by the success rule; `wall_top_z` marks the rim of containers (0 for flat targets).
    """

    name: str
    parts: tuple[Part, ...]
    rgba: tuple[float, float, float, float]
    rest_z: float
    mass: float = 0.03
    half_extent_xy: tuple[float, float] = (0.0, 0.0)
    support_z: float = 0.0
    wall_top_z: float = 0.0


@dataclasses.dataclass(frozen=True)
class Task:
    """A pick-and-place task after SIMPLER's WidowX (Bridge) tasks.

    source_xy / target_xy: ((x_lo, x_hi), (y_lo, y_hi)) uniform ranges for the body origins; with
    probability 1/2 an episode mirrors both in y so sources appear on either side. source_yaw: range of
    the source's yaw. grasp_period: the source's grasp symmetry (pi for a capsule, pi/2 for a cube), used
    by the expert to pick the nearest equivalent grasp yaw. place_yaw: the yaw the expert carries the
    source at (basket is longer in x). margin: slack added to the target's xy extent by `is_success`.
    """

    name: str
    instruction: str
    source: ObjectSpec
    target: ObjectSpec
    source_xy: tuple[tuple[float, float], tuple[float, float]]
    target_xy: tuple[tuple[float, float], tuple[float, float]]
    source_yaw: tuple[float, float] = (-math.pi / 3, math.pi / 3)
    grasp_period: float = math.pi
    place_yaw: float | None = None
    margin: float = 0.01


def _capsule(name, radius, half_len, rgba, mass):
    return ObjectSpec(name, (Part("capsule", (radius, half_len), name=name),), rgba, rest_z=radius,
                      mass=mass)


CARROT = _capsule("carrot", 0.012, 0.035, (0.95, 0.45, 0.08, 1.0), 0.03)
EGGPLANT = _capsule("eggplant", 0.019, 0.03, (0.33, 0.12, 0.42, 1.0), 0.05)
SPOON = _capsule("spoon", 0.007, 0.05, (0.78, 0.78, 0.80, 1.0), 0.02)
GREEN_BLOCK = ObjectSpec("green_block", (Part("box", (0.015, 0.015, 0.015), name="green_block"),),
                         (0.10, 0.70, 0.20, 1.0), rest_z=0.015, mass=0.02)

PLATE = ObjectSpec("plate", (Part("box", (0.075, 0.075, 0.005), (0, 0, 0.005), "plate"),),
                   (0.92, 0.92, 0.88, 1.0), rest_z=0.0, half_extent_xy=(0.075, 0.075),
                   support_z=0.01)
TOWEL = ObjectSpec("towel", (Part("box", (0.06, 0.06, 0.002), (0, 0, 0.002), "towel"),),
                   (0.30, 0.45, 0.75, 1.0), rest_z=0.0, half_extent_xy=(0.06, 0.06),
                   support_z=0.004)
YELLOW_BLOCK = ObjectSpec("yellow_block",
                          (Part("box", (0.015, 0.015, 0.015), (0, 0, 0.015), "yellow_block"),),
                          (0.95, 0.85, 0.10, 1.0), rest_z=0.0, half_extent_xy=(0.015, 0.015),
                          support_z=0.03)
# Basket: floor plus four walls; the inner footprint is 0.124 x 0.104 m, the rim 5 cm high.
BASKET = ObjectSpec(
    "basket",
    (
        Part("box", (0.07, 0.06, 0.004), (0, 0, 0.004), "basket_floor"),
        Part("box", (0.004, 0.06, 0.025), (0.066, 0, 0.025), "basket_wall_xp"),
        Part("box", (0.004, 0.06, 0.025), (-0.066, 0, 0.025), "basket_wall_xn"),
        Part("box", (0.07, 0.004, 0.025), (0, 0.056, 0.025), "basket_wall_yp"),
        Part("box", (0.07, 0.004, 0.025), (0, -0.056, 0.025), "basket_wall_yn"),
    ),
    (0.75, 0.60, 0.35, 1.0), rest_z=0.0, half_extent_xy=(0.062, 0.052), support_z=0.008,
    wall_top_z=0.05)

_SRC_XY = ((0.24, 0.35), (0.07, 0.13))
_TGT_XY = ((0.26, 0.34), (-0.13, -0.08))

TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("put_carrot_on_plate", "put carrot on plate", CARROT, PLATE, _SRC_XY, _TGT_XY),
        Task("put_eggplant_in_basket", "put eggplant in basket", EGGPLANT, BASKET, _SRC_XY,
             ((0.28, 0.34), (-0.14, -0.10)), place_yaw=0.0),
        Task("put_spoon_on_towel", "put spoon on towel", SPOON, TOWEL, _SRC_XY, _TGT_XY),
        Task("stack_green_block_on_yellow_block", "stack the green block on the yellow block",
             GREEN_BLOCK, YELLOW_BLOCK, _SRC_XY, ((0.26, 0.34), (-0.12, -0.06)),
             source_yaw=(-math.pi / 4, math.pi / 4), grasp_period=math.pi / 2, margin=0.005),
    )
}
TASK_NAMES = tuple(TASKS)


def get_task(name: str) -> Task:
    """Looks a task up by its registry name or its instruction."""
    if name in TASKS:
        return TASKS[name]
    for task in TASKS.values():
        if task.instruction == name:
            return task
    raise KeyError(f"unknown task {name!r}; known: {', '.join(TASK_NAMES)}")


def pads_touch_source(geom1, geom2, dist, pad_geoms, source_geoms):
    """bool `[...]`: whether any contact `[..., C]` joins a finger pad to a source geom (dist < 0).

    Works on MJX's contact arrays (every declared pair, inactive ones with dist > 0) and on CPU
    MuJoCo's (the active contacts only); the pair's two geoms may come in either order.
    """
    pads, source = jnp.asarray(pad_geoms), jnp.asarray(source_geoms)
    joined = ((jnp.isin(geom1, pads) & jnp.isin(geom2, source))
              | (jnp.isin(geom1, source) & jnp.isin(geom2, pads)))
    return jnp.any(joined & (jnp.asarray(dist) < 0.0), axis=-1)


def is_success(task: Task, src_pos, src_linvel, tgt_pos, released):
    """SIMPLER's rule, judged on the final state of an episode. Shapes: [B, 3], [B, 3], [B, 3], [B].

    The source counts as placed when its centre lies within the target's xy footprint plus `margin`
    (targets keep yaw 0, so the footprint is axis-aligned), it rests on the support surface or inside
    the container (centre height within 1.5 cm of its resting height there, and more than half the
    support's height above where it would rest on the table), it has come to rest (speed < 5 cm/s),
    and the gripper has let go (`released`: no finger pad touches it), so holding it on the target
    does not count. Contact, not the fingers' opening, decides the last: closed fingers stop on the
    object, at an opening that grows with its width (0.6 of full for the eggplant).

    The second height test is what tells "on the towel" from "on the table beside it": the towel is
    4 mm thick, well inside the 1.5 cm tolerance, and the xy margin reaches past its edge.
    """
    rel = src_pos[:, :2] - tgt_pos[:, :2]
    ext = jnp.asarray(task.target.half_extent_xy) + task.margin
    inside_xy = jnp.all(jnp.abs(rel) <= ext, axis=-1)
    table_height = tgt_pos[:, 2] + task.source.rest_z  # the target's origin sits on the table
    resting = jnp.abs(src_pos[:, 2] - (table_height + task.target.support_z)) < 0.015
    raised = src_pos[:, 2] - table_height > 0.5 * task.target.support_z
    still = jnp.linalg.norm(src_linvel, axis=-1) < 0.05
    return inside_xy & resting & raised & still & jnp.asarray(released)
