"""MJCF for one task scene: a WidowX 250 S arm, its parallel gripper, a table, the task's objects.

The arm's link offsets, joint axes and joint ranges are the published WidowX 250 S (6-DoF) values;
the link shapes are capsules of about the real links' size, for looks only: no arm link can reach
anything, so only the two finger pads collide. All geoms have contype = conaffinity = 0 and the
contacts are listed explicitly as <pair>s (source vs table, target parts and the two fingers), so an
MJX scene computes a fixed handful of contacts and nothing else.

Physics choices, and why:
- timestep 5 ms with implicitfast: the servo damping is integrated implicitly, so stiff position
  servos stay stable at 40 substeps per 5 Hz control step.
- Newton with few iterations: few constraints (one equality, <= 12 contacts), so Newton converges in
  2-3 iterations and every extra iteration is wasted MJX work.
- impratio 10: friction rows are 10x stiffer than normal rows, so a light object squeezed by the
  fingers does not creep out of the grasp (MuJoCo's soft friction otherwise lets it slide slowly).
- gravity compensation on the arm: the servos then track their targets with no steady-state sag, so
  the IK solution is where the gripper ends up (the real arm's servos do that with integral gain).
- arm joints carry armature (motor inertia behind the gearbox, as real servos do) so the light wrist
  links are not stiff against the integrator; joints are unlimited in physics because the controller
  clips targets to the published ranges (fewer constraint rows).
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

from sim_mjx import tasks as tasks_lib

TIMESTEP = 0.005

# WidowX 250 S joints: (name, axis, offset of the child body from its parent [m], range [rad]).
ARM_JOINTS = (
    ("waist", "0 0 1", (0.0, 0.0, 0.072), (-math.pi, math.pi)),
    ("shoulder", "0 1 0", (0.0, 0.0, 0.03865), (-1.8849556, 1.9896753)),
    ("elbow", "0 1 0", (0.04975, 0.0, 0.25), (-2.1467550, 1.6057029)),
    ("forearm_roll", "1 0 0", (0.175, 0.0, 0.0), (-math.pi, math.pi)),
    ("wrist_angle", "0 1 0", (0.075, 0.0, 0.0), (-1.7453293, 2.1467550)),
    ("wrist_rotate", "1 0 0", (0.065, 0.0, 0.0), (-math.pi, math.pi)),
)
ARM_JOINT_NAMES = tuple(j[0] for j in ARM_JOINTS)
JOINT_LOW = np.array([j[3][0] for j in ARM_JOINTS])
JOINT_HIGH = np.array([j[3][1] for j in ARM_JOINTS])
# Gripper link -> fingers link (ee_arm 0.043 + gripper bar 0.023) -> ee_gripper point (0.027575).
FINGERS_OFFSET = 0.066
EE_OFFSET = FINGERS_OFFSET + 0.027575
# Finger slide range (each finger's distance from the centre line), as published.
FINGER_CLOSED, FINGER_OPEN = 0.015, 0.037
# Inner pad face sits this far inside the finger joint position: gap 10 mm closed, 54 mm open.
PAD_INSET = 0.010
PAD_HALF = (0.016, 0.005, 0.011)  # along approach, across (thickness), width
# Pads end 8 mm beyond the EE point, so the EE point is a grasp centre and the tips stay above it.
PAD_TIP_BEYOND_EE = 0.008

ARM_MASS = (0.48, 0.43, 0.23, 0.22, 0.085, 0.073)
ARM_ARMATURE = (0.05, 0.05, 0.04, 0.01, 0.01, 0.01)
ARM_KP = (40.0, 60.0, 40.0, 10.0, 10.0, 6.0)
FINGER_KP, FINGER_FORCE, FINGER_ARMATURE = 1000.0, 6.0, 0.1

CAMERA_NAME = "primary"
EE_SITE = "ee"
# Bridge's over-the-shoulder view: behind and to the left of the base, looking down at the workspace.
CAMERA_POS = (-0.08, 0.30, 0.62)
CAMERA_LOOKAT = (0.31, -0.03, 0.0)
CAMERA_FOVY = 45.0

TABLE_RGBA = (0.55, 0.42, 0.30, 1.0)
ARM_RGBA = (0.12, 0.12, 0.13, 1.0)
FINGER_RGBA = (0.25, 0.25, 0.27, 1.0)


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _look_at_xyaxes(pos, target) -> str:
    """MJCF xyaxes of a camera at `pos` looking at `target` with world z up (camera looks along -z)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return _fmt(np.concatenate([right, up]))


def _geom(part: tasks_lib.Part, rgba, mass=None, extra="") -> str:
    attrs = f'name="{part.name}" type="{part.kind}" size="{_fmt(part.size)}" pos="{_fmt(part.pos)}"'
    attrs += f' rgba="{_fmt(rgba)}"'
    if part.kind == "capsule":  # capsules lie along the body x axis
        attrs += ' euler="0 90 0"'
    if mass is not None:
        attrs += f' mass="{mass:.6g}"'
    return f"<geom {attrs} {extra}/>"


def _arm_xml() -> str:
    """Nested bodies of the arm; each link's capsule runs from its joint to the next joint."""
    xml_open, xml_close = [], []
    for i, (name, axis, offset, _) in enumerate(ARM_JOINTS):
        nxt = ARM_JOINTS[i + 1][2] if i + 1 < len(ARM_JOINTS) else (0.04, 0.0, 0.0)
        link = (f'<geom name="{name}_link" type="capsule" fromto="0 0 0 {_fmt(nxt)}" size="0.022"'
                f' rgba="{_fmt(ARM_RGBA)}" mass="{ARM_MASS[i]}"/>')
        xml_open.append(
            f'<body name="{name}_link" pos="{_fmt(offset)}" gravcomp="1">'
            f'<joint name="{name}" axis="{axis}" armature="{ARM_ARMATURE[i]}" damping="0.1"/>{link}')
        xml_close.append("</body>")
    pad_x = EE_OFFSET - FINGERS_OFFSET + PAD_TIP_BEYOND_EE - PAD_HALF[0]
    fingers = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        pad_y = -sign * (PAD_INSET - PAD_HALF[1])
        fingers.append(
            f'<body name="{side}_finger" pos="{FINGERS_OFFSET} 0 0" gravcomp="1">'
            f'<joint name="{side}_finger" type="slide" axis="0 {sign:g} 0" armature="{FINGER_ARMATURE}"'
            f' damping="2"/>'
            f'<geom name="{side}_pad" type="box" size="{_fmt(PAD_HALF)}" pos="{pad_x:.6g} {pad_y:.6g} 0"'
            f' rgba="{_fmt(FINGER_RGBA)}" mass="0.016" friction="1.5 0.01 0.0001"/></body>')
    # The EE frame is the ee_gripper point turned so that a top-down gripper has identity rotation
    # (x forward, z up, fingers closing along y): roll/pitch/yaw then stay far from gimbal lock.
    gripper = (
        f'<geom name="palm" type="box" size="0.012 0.03 0.012" pos="0.045 0 0" rgba="{_fmt(ARM_RGBA)}"'
        f' mass="0.03"/>'
        f'<site name="{EE_SITE}" pos="{EE_OFFSET} 0 0" euler="0 -90 0" size="0.005"/>'
        + "".join(fingers))
    return "".join(xml_open) + gripper + "".join(reversed(xml_close))


def build_mjcf(task_name: str) -> str:
    """The MJCF string of one task's scene (the arm at the base-frame origin, table top at z = 0)."""
    task = tasks_lib.get_task(task_name)
    src, tgt = task.source, task.target
    src_geoms = "".join(_geom(p, src.rgba, mass=src.mass, extra='friction="1.2 0.01 0.0001"')
                        for p in src.parts)
    tgt_geoms = "".join(_geom(p, tgt.rgba) for p in tgt.parts)
    pairs = []
    for sp in src.parts:
        pairs.append(f'<pair geom1="table" geom2="{sp.name}" friction="1 1 0.005 0.0001 0.0001"/>')
        for tp in tgt.parts:
            pairs.append(f'<pair geom1="{tp.name}" geom2="{sp.name}" friction="1 1 0.005 0.0001 0.0001"/>')
        for side in ("left", "right"):
            pairs.append(f'<pair geom1="{side}_pad" geom2="{sp.name}" condim="4"'
                         f' friction="1.5 1.5 0.01 0.0001 0.0001"/>')
    return f"""<mujoco model="widowx_{task.name}">
    <compiler angle="degree" autolimits="true"/>
    <option timestep="{TIMESTEP}" integrator="implicitfast" solver="Newton" iterations="4"
            ls_iterations="6" cone="pyramidal" impratio="10"/>
    <visual><global offwidth="256" offheight="256"/></visual>
    <default><geom contype="0" conaffinity="0"/></default>
    <worldbody>
      <light name="sun" pos="0.3 0 1.5" dir="0 0 -1" directional="true"/>
      <geom name="table" type="plane" size="0.6 0.6 0.01" pos="0.3 0 0" rgba="{_fmt(TABLE_RGBA)}"/>
      <camera name="{CAMERA_NAME}" pos="{_fmt(CAMERA_POS)}" fovy="{CAMERA_FOVY}"
              xyaxes="{_look_at_xyaxes(CAMERA_POS, CAMERA_LOOKAT)}"/>
      <body name="base_link">
        <geom name="base" type="box" size="0.05 0.05 0.036" pos="0 0 0.036" rgba="{_fmt(ARM_RGBA)}"/>
        {_arm_xml()}
      </body>
      <body name="{src.name}" pos="0.3 0.1 {src.rest_z}">
        <freejoint name="{src.name}_joint"/>
        {src_geoms}
      </body>
      <body name="{tgt.name}" mocap="true" pos="0.3 -0.1 0">
        {tgt_geoms}
      </body>
    </worldbody>
    <contact>
      {"".join(pairs)}
    </contact>
    <equality>
      <joint joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0"/>
    </equality>
    <actuator>
      {"".join(f'<position name="{n}" joint="{n}" kp="{kp}" dampratio="1" ctrlrange="{lo:.7g} {hi:.7g}"/>'
               for (n, _, _, (lo, hi)), kp in zip(ARM_JOINTS, ARM_KP))}
      <position name="gripper" joint="left_finger" kp="{FINGER_KP}" dampratio="1"
                ctrlrange="{FINGER_CLOSED} {FINGER_OPEN}" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    </actuator>
  </mujoco>
  """


@functools.lru_cache(maxsize=None)
def build_model(task_name: str) -> mujoco.MjModel:
    """Compiled CPU MuJoCo model of a task scene (cached; treat as read-only)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(task_name))
