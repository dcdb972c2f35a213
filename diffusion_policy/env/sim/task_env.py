"""The ChicGrasp robosuite environment: UR10e + dual-jaw gripper on a pedestal, a red table with
one articulated carcass, an overhead shackle and the two side cameras.

``ChicGraspEnv`` is a plain robosuite ``ManipulationEnv`` (so robosuite's own camera-observation
path can be measured against the cell's renderer); the 5-D action semantics, success and failure
bookkeeping live in ``cell.py``. The robot base frame is the world frame shifted up to the table
top: base z = 0 is the table surface.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import Arena
from robosuite.models.tasks import ManipulationTask

from . import dual_jaw_gripper as _gripper  # noqa: F401  (registers the gripper with robosuite)
from . import ur10e as _ur10e  # noqa: F401  (registers the robot with robosuite)
from .carcass import SKIN_MATERIALS, CarcassSpec, carcass_mjcf, carcass_skin_assets
from .dual_jaw_gripper import JAW_SPACING_M
from .mjcf import fmt, look_at_quat, write_temp_xml
from .ur10e import TOOL_DOWN_R

TABLE_TOP_Z_M = 0.80  # world height of the table top = robot base height
ROBOT_NAME = "ChicGraspUR10e"
GRIPPER_NAME = "DualJawPneumaticGripper"
SIDE_CAMERAS = ("left_cam", "right_cam")
SHACKLE_SLOT_HALF_WIDTH_M = 0.012  # between the shank (9 mm) and the hock (14 mm) radius
SHACKLE_PLATE_DROP_M = 0.030  # slot plate below the TCP hook position (legs set down in the slots)
# The shackle's frame: short rods up from the slots' backs, a bar joining them low enough for the
# arm's wrist (0.22-0.35 m above the TCP with the tool down, reaching 0.2 m back from it) to pass
# over it, and a stem back to the hanger, which rises behind the wrist: the arm's links collide with
# all of it, so the rehang path must clear it
SHACKLE_BAR_HEIGHT_M = 0.12  # above the slot plates
SHACKLE_HANGER_SETBACK_M = 0.26  # behind the slots' centres (away from the mouth)
SHACKLE_SLOT_INSET_M = 0.002  # slot centres inside the jaw spacing (see _shackle_xml)
SHACKLE_ENTRY_CLEARANCE_M = 0.005  # the legs slide into the slots this much higher, then are set down
# table looks: the plain nominal one first, then textured variants a randomized episode may switch to
TABLE_MATERIALS = ("table_mat", "table_mat_speckle", "table_mat_grid", "table_mat_brushed")


@dataclass
class CellGeometry:
    """Where things stand, robot base frame (metres)."""

    carcass_nominal_xy_m: tuple = (0.85, 0.0)  # carcass frame origin (torso centre on the table)
    carcass_nominal_yaw_deg: float = 0.0  # 0: legs point at the robot (-x)
    table_centre_xy_m: tuple = (0.75, 0.0)
    table_half_size_m: tuple = (0.45, 0.5)
    shackle_pos_m: tuple = (0.35, -0.45, 0.75)  # TCP position with the legs in the slots
    shackle_mouth_dir_x: float = 1.0  # +1: slots open towards +x (the table), -1: towards the robot
    left_camera_pos_m: tuple = (0.62, 0.72, 0.55)
    right_camera_pos_m: tuple = (0.62, -0.72, 0.55)
    camera_target_m: tuple = (0.68, 0.0, 0.02)
    side_camera_fovy_deg: float = 45.0


def osc_pose_absolute_config(kp: float = 300.0) -> dict:
    """robosuite composite controller config: OSC_POSE, absolute targets in the base frame.

    A custom robot's default controller is ignored by robosuite, so the cell always passes this.
    Orientation is commanded constant (tool down): OSC_POSITION lets the tool tilt ~10 deg under a
    2.5 kg bird, OSC_POSE holds it within 2 deg.
    """
    return {
        "type": "BASIC",
        "body_parts": {  # already flattened (robosuite's loader turns "arms": {"right"} into "right")
                "right": {
                    "type": "OSC_POSE",
                    "input_max": 10.0, "input_min": -10.0,  # absolute input: only the workspace box limits
                    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
                    "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
                    "kp": kp, "damping_ratio": 1.0, "impedance_mode": "fixed",
                    "kp_limits": [0, 1000], "damping_ratio_limits": [0, 10],
                    "position_limits": None, "orientation_limits": None,
                    "uncouple_pos_ori": True, "input_type": "absolute", "input_ref_frame": "base",
                    "interpolation": None, "ramp_ratio": 0.2,
                    "gripper": {"type": "GRIP", "use_action_scaling": False},
                }
        },
    }


def _shackle_xml(geom: CellGeometry) -> str:
    s = np.asarray(geom.shackle_pos_m, dtype=np.float64)
    # slots must lie along the jaw axis (base y, fixed tool orientation): the mouth faces +x or -x
    mouth = 1.0 if geom.shackle_mouth_dir_x >= 0 else -1.0
    yaw = 0.0 if mouth < 0 else np.pi  # shackle frame x points into the slots (away from the mouth)
    plate_z = s[2] - SHACKLE_PLATE_DROP_M
    w = SHACKLE_SLOT_HALF_WIDTH_M
    prongs = []
    # a bird hanging from the jaws has its shanks sloping in towards its hips: at plate height they
    # run 0.5-4 mm inside the jaw lines (measured over chi_2 and chi_3), with 2.5-3.5 mm of clearance
    # in the slot; slots on the jaw lines caught narrow birds' shanks on their inner prongs, 4.5 mm
    # inside caught wide birds' on the outer ones (scripted expert, 30 episodes per bird)
    half = JAW_SPACING_M / 2 - SHACKLE_SLOT_INSET_M
    prong_x, prong_half_len = -0.01, 0.035  # the mouth end is at prong_x - prong_half_len
    a, L, t = np.deg2rad(35), 0.02, 0.004  # flare angle to the slot, half length, half thickness
    for side, y_world in (("left", half), ("right", -half)):
        y0 = y_world * np.cos(yaw)  # frame y is world -y when the shackle is turned round
        for k, sgn in enumerate((1.0, -1.0)):
            yc = y0 + sgn * (w + 0.008)
            prongs.append(f'<geom name="shackle_{side}_prong{k}" type="box" size="{fmt([prong_half_len, 0.008, 0.004])}" '
                          f'pos="{fmt([prong_x, yc, 0])}" rgba="0.75 0.75 0.8 1" group="1" friction="0.6 0.005 0.0001"/>')
            # flared mouth guides a swinging leg into the slot: a plate splayed outwards whose inner
            # face starts exactly on the prong's inner edge (no lip narrowing the mouth)
            ang = -sgn * a
            fx = prong_x - prong_half_len - L * np.cos(a) + t * np.sin(a)
            fy = y0 + sgn * (w + L * np.sin(a) + t * np.cos(a))
            prongs.append(f'<geom name="shackle_{side}_flare{k}" type="box" size="{fmt([L, t, 0.004])}" '
                          f'pos="{fmt([fx, fy, 0])}" quat="{fmt([np.cos(ang / 2), 0, 0, np.sin(ang / 2)])}" '
                          f'rgba="0.75 0.75 0.8 1" group="1"/>')
        prongs.append(f'<geom name="shackle_{side}_back" type="box" size="0.006 {fmt(w + 0.016)} 0.004" '
                      f'pos="{fmt([0.031, y0, 0])}" rgba="0.75 0.75 0.8 1" group="1"/>')
        prongs.append(f'<geom name="shackle_{side}_tie" type="box" size="0.012 0.006 0.004" '
                      f'pos="{fmt([0.04, y0, 0])}" rgba="0.75 0.75 0.8 1" group="1"/>')
        prongs.append(f'<site name="shackle_{side}_slot" pos="{fmt([0.0, y0, 0])}" size="0.004" group="3"/>')
    return f"""
    <body name="shackle" pos="{fmt([s[0], s[1], plate_z + TABLE_TOP_Z_M])}" quat="{fmt([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])}">
      {''.join(prongs)}
      <geom name="shackle_left_rod" type="cylinder" size="0.006 {fmt(SHACKLE_BAR_HEIGHT_M / 2)}" pos="{fmt([0.04, JAW_SPACING_M / 2, SHACKLE_BAR_HEIGHT_M / 2])}"
            rgba="0.6 0.6 0.65 1" group="1"/>
      <geom name="shackle_right_rod" type="cylinder" size="0.006 {fmt(SHACKLE_BAR_HEIGHT_M / 2)}" pos="{fmt([0.04, -JAW_SPACING_M / 2, SHACKLE_BAR_HEIGHT_M / 2])}"
            rgba="0.6 0.6 0.65 1" group="1"/>
      <geom name="shackle_bar" type="box" size="0.008 {fmt(JAW_SPACING_M / 2 + 0.02)} 0.008" pos="0.04 0 {fmt(SHACKLE_BAR_HEIGHT_M)}"
            rgba="0.6 0.6 0.65 1" group="1"/>
      <geom name="shackle_stem" type="box" size="{fmt((SHACKLE_HANGER_SETBACK_M - 0.04) / 2)} 0.008 0.008"
            pos="{fmt([(SHACKLE_HANGER_SETBACK_M + 0.04) / 2, 0, SHACKLE_BAR_HEIGHT_M])}" rgba="0.6 0.6 0.65 1" group="1"/>
      <geom name="shackle_hanger" type="cylinder" size="0.008 0.4" pos="{fmt([SHACKLE_HANGER_SETBACK_M, 0, SHACKLE_BAR_HEIGHT_M + 0.4])}"
            rgba="0.5 0.5 0.55 1" group="1"/>
    </body>"""


def arena_xml(spec: CarcassSpec, geom: CellGeometry) -> str:
    z0 = TABLE_TOP_Z_M
    tx, ty = geom.table_centre_xy_m
    hx, hy = geom.table_half_size_m
    legs = "".join(
        f'<geom name="table_leg{i}" type="cylinder" size="0.025 {fmt(z0 / 2 - 0.02)}" '
        f'pos="{fmt([tx + sx * (hx - 0.05), ty + sy * (hy - 0.05), z0 / 2 - 0.02])}" rgba="0.3 0.3 0.3 1" '
        f'group="1" contype="0" conaffinity="0"/>'
        for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]))
    cams = []
    for name, pos in zip(SIDE_CAMERAS, (geom.left_camera_pos_m, geom.right_camera_pos_m)):
        wpos = np.asarray(pos) + [0, 0, z0]
        q = look_at_quat(wpos, np.asarray(geom.camera_target_m) + [0, 0, z0])
        cams.append(f'<camera name="{name}" mode="fixed" pos="{fmt(wpos)}" quat="{fmt(q)}" '
                    f'fovy="{geom.side_camera_fovy_deg}"/>')
    cx, cy = geom.carcass_nominal_xy_m
    carcass = carcass_mjcf(spec, material=SKIN_MATERIALS[0]).replace('<body name="carcass" pos="0 0 0">',
                                         f'<body name="carcass" pos="{fmt([cx, cy, z0 + 0.002])}">', 1)
    return f"""<mujoco model="chicgrasp_arena">
  <asset>
    <texture builtin="gradient" height="128" rgb1=".9 .9 1." rgb2=".2 .3 .4" type="skybox" width="128"/>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.55 0.55 0.55" rgb2="0.45 0.45 0.45"
             width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="6 6" reflectance="0.2"/>
    <material name="table_mat" rgba="0.78 0.12 0.12 1" reflectance="0.05" specular="0.2"/>
    <texture name="table_speckle_tex" type="2d" builtin="flat" mark="random" random="0.2" rgb1="1 1 1"
             markrgb="0.72 0.72 0.72" width="128" height="128"/>
    <material name="table_mat_speckle" texture="table_speckle_tex" texrepeat="6 6" rgba="0.78 0.12 0.12 1"
              reflectance="0.05" specular="0.2"/>
    <texture name="table_grid_tex" type="2d" builtin="checker" mark="edge" rgb1="1 1 1" rgb2="0.9 0.9 0.9"
             markrgb="0.6 0.6 0.6" width="64" height="64"/>
    <material name="table_mat_grid" texture="table_grid_tex" texrepeat="12 12" rgba="0.78 0.12 0.12 1"
              reflectance="0.05" specular="0.2"/>
    <texture name="table_brushed_tex" type="2d" builtin="gradient" rgb1="1 1 1" rgb2="0.78 0.78 0.78"
             width="64" height="64"/>
    <material name="table_mat_brushed" texture="table_brushed_tex" texrepeat="1 10" rgba="0.78 0.12 0.12 1"
              reflectance="0.05" specular="0.35"/>
    {carcass_skin_assets()}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="4 4 0.125" material="floor_mat" group="1" condim="3"/>
    <light name="key" pos="0.7 0.4 2.6" dir="0 -0.1 -1" directional="false" diffuse="0.75 0.75 0.75"
           specular="0.2 0.2 0.2" castshadow="true"/>
    <light name="fill" pos="-0.5 -0.8 2.2" dir="0.4 0.4 -1" directional="true" diffuse="0.35 0.35 0.35"
           specular="0 0 0" castshadow="false"/>
    <geom name="pedestal" type="cylinder" size="0.12 {fmt(z0 / 2)}" pos="0 0 {fmt(z0 / 2)}"
          rgba="0.25 0.25 0.28 1" group="1" contype="0" conaffinity="0"/>  <!-- the arm stands in it -->
    <body name="table" pos="{fmt([tx, ty, z0 - 0.02])}">
      <geom name="table_top" type="box" size="{fmt([hx, hy, 0.02])}" material="table_mat" group="1"
            friction="0.5 0.005 0.0001" priority="0"/>
    </body>
    {legs}
    {''.join(cams)}
    <camera name="frontview" mode="fixed" pos="{fmt([2.0, 0, z0 + 0.9])}"
            quat="{fmt(look_at_quat([2.0, 0, z0 + 0.9], [0.5, -0.15, z0 + 0.25]))}" fovy="50"/>
    {_shackle_xml(geom)}
    {carcass}
  </worldbody>
</mujoco>
"""


class ChicGraspArena(Arena):
    def __init__(self, spec: CarcassSpec, geom: CellGeometry):
        path = write_temp_xml(arena_xml(spec, geom), "chicgrasp_arena_")
        try:
            super().__init__(path)
        finally:
            os.unlink(path)


class ChicGraspEnv(ManipulationEnv):
    """robosuite environment of the cell; actions are robosuite's 8-D
    ``[x, y, z, rx, ry, rz, g_L, g_R]`` (absolute base-frame pose, jaw bits)."""

    def __init__(self, carcass: CarcassSpec, geometry: CellGeometry | None = None, control_freq: float = 10.0,
                 osc_kp: float = 300.0, use_camera_obs: bool = False, camera_names=None,
                 camera_heights: int = 96, camera_widths: int = 96, has_offscreen_renderer: bool | None = None,
                 controller_decimation: int = 2, seed: int | None = None,
                 target_interpolation: str = "step"):
        if target_interpolation not in ("step", "linear"):
            raise ValueError(f"target_interpolation={target_interpolation!r} is not one of 'step', 'linear'")
        self.carcass_spec = carcass
        self.controller_decimation = max(1, int(controller_decimation))
        self.target_interpolation = target_interpolation
        self._substep = 0
        self._goal_last = None  # the last control step's target (base frame): linear ramps from it
        self._ramp = None  # this control step's (start, target - start, substeps)
        self.geometry = geometry or CellGeometry()
        if has_offscreen_renderer is None:
            has_offscreen_renderer = use_camera_obs
        super().__init__(
            robots=ROBOT_NAME,
            controller_configs=osc_pose_absolute_config(osc_kp),
            gripper_types=GRIPPER_NAME,
            base_types="default",
            initialization_noise=None,
            use_camera_obs=use_camera_obs,
            has_renderer=False,
            has_offscreen_renderer=has_offscreen_renderer,
            render_camera=None,
            control_freq=control_freq,
            lite_physics=True,
            horizon=10 ** 9,
            ignore_done=True,
            hard_reset=False,
            camera_names=list(camera_names) if camera_names else ["frontview"],
            camera_heights=camera_heights,
            camera_widths=camera_widths,
            seed=seed,
        )

    # robosuite hooks -------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        self.robots[0].robot_model.set_base_xpos([0.0, 0.0, TABLE_TOP_Z_M])
        arena = ChicGraspArena(self.carcass_spec, self.geometry)
        arena.set_origin([0, 0, 0])
        self.model = ManipulationTask(mujoco_arena=arena,
                                      mujoco_robots=[r.robot_model for r in self.robots],
                                      mujoco_objects=[])
        # robosuite derives inertia from group-0 geoms only; ours are visible group-1 primitives that
        # carry their own masses, so count both groups.
        self.model.root.find("compiler").set("inertiagrouprange", "0 1")
        # robosuite's merge drops an arena's <visual>: a 1024 shadow map (MuJoCo's default is 4096)
        vis = self.model.root.find("visual")
        if vis is None:
            vis = ET.SubElement(self.model.root, "visual")
        quality = vis.find("quality")
        if quality is None:
            quality = ET.SubElement(vis, "quality")
        quality.set("shadowsize", "1024")
        # primitives drawn with 20 x 12 facets instead of 28 x 16: a third fewer triangles a frame
        # (the bird's visual shell is ~15 of them) and no visible difference at 96 x 96
        quality.set("numslices", "20")
        quality.set("numstacks", "12")

    def _setup_references(self):
        super()._setup_references()

    def _reset_internal(self):
        super()._reset_internal()
        self._goal_last = None  # a new episode's first target is not ramped

    def _pre_action(self, action, policy_step=False):
        # robosuite recomputes the OSC torques every 2 ms physics step, which is most of a control
        # step's cost; holding them for `controller_decimation` steps (250 Hz, below a UR's 500 Hz
        # servo rate) changes the tracking by well under a millimetre
        # `linear` ramps the position goal from the previous step's target to this one over the
        # control step, as a servo interpolator does between timestamped targets (a 10 Hz step
        # target would kick the OSC with kp times the whole step at every control tick)
        if policy_step:  # this control step's goal: from where the last one ended to its target
            self._substep = 0
            target = np.array(action[:3], dtype=np.float64)
            start = self._goal_last if self.target_interpolation == "linear" else None
            start = target if start is None else start
            self._ramp = (start, target - start,
                          max(1, int(round(self.control_timestep / self.model_timestep))))
            self._goal_last = target  # the ramp always ends on it (alpha reaches 1 by the step's end)
        if self._substep % self.controller_decimation == 0:
            start, delta, n = self._ramp
            goal = start + min(1.0, (self._substep + self.controller_decimation) / n) * delta
            if policy_step:  # set_goal takes the ramp's first point with the orientation
                action = np.array(action, dtype=np.float64)
                action[:3] = goal
            elif self.target_interpolation == "linear":
                self.robots[0].part_controllers["right"].goal_pos = goal
            super()._pre_action(action, policy_step)
        self._substep += 1

    def reward(self, action=None):
        return 0.0

    def _check_success(self):
        return False  # success is the cell's three-condition check (cell.py)

    # helpers -------------------------------------------------------------------------------
    @property
    def base_pos_world(self) -> np.ndarray:
        return np.array([0.0, 0.0, TABLE_TOP_Z_M])

    @staticmethod
    def tool_down_rotvec() -> np.ndarray:
        from scipy.spatial.transform import Rotation
        return Rotation.from_matrix(TOOL_DOWN_R).as_rotvec()
