"""UR10e arm for the simulated cell: kinematics from UR's published DH parameters, MJCF with
primitive (capsule/cylinder) links, published joint limits, link masses and joint torque limits.

The MJCF is generated (no meshes) and registered with robosuite from this package as
``ChicGraspUR10e``; never edit robosuite's own robot files for it.
"""
from __future__ import annotations

import os

import numpy as np
from robosuite.models.robots.manipulators.manipulator_model import ManipulatorModel
from robosuite.robots import register_robot_class

from .mjcf import fmt, mat_to_quat_wxyz, write_temp_xml

from diffusion_policy.control.ur10e_kinematics import (  # noqa: F401 (re-exported)
    DH_A, DH_ALPHA, DH_D, JOINT_LIMITS, JOINT_NAMES, TOOL_DOWN_R, dh_transform,
    forward_kinematics, solve_ik)

TORQUE_LIMITS_NM = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
# Published link masses (kg): shoulder, upper arm, forearm, wrist 1-3 (base 4.0 kg is fixed).
LINK_MASSES_KG = np.array([7.369, 13.051, 3.989, 2.1, 1.98, 0.615])
BASE_MASS_KG = 4.0
LINK_RADII_M = np.array([0.075, 0.06, 0.05, 0.045, 0.045, 0.045])


# Collision classes (MuJoCo: two geoms collide when contype of one & conaffinity of the other).
# The cell (table, shackle, carcass, floor) keeps MuJoCo's 1/1; the arm's links are 2/1, so they
# collide with the cell but not with each other (their capsules overlap at the compact wrist, as
# DH collapses UR's link offsets); the gripper is set to 4/1 at run time (cell.py), so arm and
# gripper never touch each other either. A link touching the cell is a `collision` for the judge.
ARM_CONTYPE, GRIPPER_CONTYPE, CELL_CONAFFINITY = 2, 4, 1
_ARM_COLLIDE = f'contype="{ARM_CONTYPE}" conaffinity="{CELL_CONAFFINITY}"'


def _link_geoms(i: int, rgba: str) -> str:
    """Capsules along the DH segments of link i (in the frame before joint i+1's transform)."""
    r = LINK_RADII_M[i]
    d, a = DH_D[i], DH_A[i]
    parts = []
    # joint housing: a cylinder around the joint axis (z of this body)
    parts.append(f'<geom name="link{i + 1}_housing" type="cylinder" size="{fmt(r * 1.05)} '
                 f'{fmt(r * 0.9)}" rgba="0.2 0.2 0.2 1" group="1" mass="0.001" {_ARM_COLLIDE}/>')
    main_mass = LINK_MASSES_KG[i]
    segs = []
    if abs(d) > 1e-9:
        segs.append(((0, 0, 0), (0, 0, d)))
    if abs(a) > 1e-9:
        segs.append(((0, 0, d), (a, 0, d)))
    for k, (p0, p1) in enumerate(segs):
        m = main_mass / len(segs)
        parts.append(f'<geom name="link{i + 1}_seg{k}" type="capsule" fromto="{fmt(p0)} {fmt(p1)}" '
                     f'size="{fmt(r * 0.85)}" rgba="{rgba}" group="1" mass="{fmt(m)}" {_ARM_COLLIDE}/>')
    if not segs:
        parts.append(f'<geom name="link{i + 1}_seg0" type="sphere" size="{fmt(r * 0.85)}" '
                     f'rgba="{rgba}" group="1" mass="{fmt(main_mass)}" {_ARM_COLLIDE}/>')
    return "\n".join(parts)


def ur10e_mjcf() -> str:
    """The arm's MJCF: body ``link{i}`` carries joint i about its local z (DH convention)."""
    blue, grey = "0.49 0.68 0.8 1", "0.82 0.82 0.82 1"
    bodies_open, bodies_close = [], []
    for i in range(6):
        if i == 0:
            pos, quat = np.zeros(3), np.array([1.0, 0, 0, 0])
        else:
            T = dh_transform(0.0, DH_D[i - 1], DH_A[i - 1], DH_ALPHA[i - 1])
            pos, quat = T[:3, 3], mat_to_quat_wxyz(T[:3, :3])
        lo, hi = JOINT_LIMITS[i]
        bodies_open.append(
            f'<body name="link{i + 1}" pos="{fmt(pos)}" quat="{fmt(quat)}">\n'
            f'<joint name="{JOINT_NAMES[i]}" type="hinge" axis="0 0 1" limited="true" '
            f'range="{fmt([lo, hi])}" damping="0.5" frictionloss="0.1" armature="{fmt(2.0 / (i + 1))}"/>\n'
            + _link_geoms(i, blue if i in (0, 3, 4) else grey))
        bodies_close.append("</body>")
    T6 = dh_transform(0.0, DH_D[5], DH_A[5], DH_ALPHA[5])
    flange = (f'<body name="right_hand" pos="{fmt(T6[:3, 3])}" quat="{fmt(mat_to_quat_wxyz(T6[:3, :3]))}">'
              '<site name="flange" size="0.005" rgba="1 0 0 0" group="2"/></body>')
    chain = "\n".join(bodies_open) + "\n" + flange + "\n" + "\n".join(reversed(bodies_close))
    actuators = "\n".join(
        f'<motor name="torq_j{i + 1}" joint="{JOINT_NAMES[i]}" ctrllimited="true" '
        f'ctrlrange="{fmt([-TORQUE_LIMITS_NM[i], TORQUE_LIMITS_NM[i]])}"/>' for i in range(6))
    return f"""<mujoco model="ur10e">
  <compiler angle="radian" inertiafromgeom="true"/>
  <actuator>
{actuators}
  </actuator>
  <worldbody>
    <body name="base" pos="0 0 0">
      <inertial diaginertia="0 0 0" mass="0" pos="0 0 0"/>
      <body name="fixed_base_link" pos="0 0 0">
        <site name="right_center" pos="0 0 0" size="0.01" rgba="1 0.3 0.3 0" group="2"/>
        <geom name="base_col" type="cylinder" size="0.095 0.04" pos="0 0 0.04" rgba="0.2 0.2 0.2 1"
              group="1" mass="{BASE_MASS_KG}" {_ARM_COLLIDE}/>
        {chain}
      </body>
    </body>
  </worldbody>
</mujoco>
"""


# Flange -> tool-down rest pose used for the start configuration (base frame): TCP above the table.
HOME_TCP_POS_M = np.array([0.62, 0.0, 0.30])
_Q_SEED = np.array([np.pi, -2.0, 2.0, -1.5708, -1.5708, np.pi / 2])


def home_qpos(tcp_offset_m: float) -> np.ndarray:
    """Joint angles putting a tool ``tcp_offset_m`` along the flange z at HOME_TCP_POS_M, pointing
    down, elbow up (the shape an operator would start from)."""
    tool = np.eye(4)
    tool[2, 3] = tcp_offset_m
    return solve_ik(HOME_TCP_POS_M, TOOL_DOWN_R, _Q_SEED, tool)


@register_robot_class("FixedBaseRobot")
class ChicGraspUR10e(ManipulatorModel):
    """UR10e from DH parameters with capsule links (robosuite manipulator model)."""

    arms = ["right"]
    tcp_offset_m = 0.20  # flange -> TCP (pad centre) of the dual-jaw gripper, for the home pose

    def __init__(self, idn=0):
        path = write_temp_xml(ur10e_mjcf(), "chicgrasp_ur10e_")
        try:
            super().__init__(path, idn=idn)
        finally:
            os.unlink(path)

    @property
    def default_base(self):
        return "NullMount"

    @property
    def default_gripper(self):
        return {"right": "DualJawPneumaticGripper"}

    @property
    def default_controller_config(self):
        return {"right": "default_ur5e"}  # ignored by robosuite for custom robots: pass it explicitly

    @property
    def init_qpos(self):
        return home_qpos(self.tcp_offset_m)

    @property
    def base_xpos_offset(self):
        return {"bins": (-0.5, -0.1, 0), "empty": (-0.6, 0, 0),
                "table": lambda table_length: (-0.16 - table_length / 2, 0, 0)}

    @property
    def top_offset(self):
        return np.array((0, 0, 1.0))

    @property
    def _horizontal_radius(self):
        return 0.5

    @property
    def arm_type(self):
        return "single"
