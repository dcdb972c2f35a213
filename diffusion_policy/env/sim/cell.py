"""``ChicGraspSimCell``: the simulated ChicGrasp cell behind the ``Cell`` protocol.

Usage (what scripts and Hydra task configs call)::

    from diffusion_policy.env.sim import make_sim_cell
    cell = make_sim_cell({"exemplar": "chi_1", "cameras": ["eye_in_hand_rgb"], "image_hw": [96, 96]})
    obs = cell.reset(seed=3)                 # dict of (n_obs_steps, ...) arrays
    t0 = cell.now()
    cell.exec_actions(actions, t0 + cell.control_dt_s * np.arange(1, len(actions) + 1))
    cell.info()                              # success, failure_reason, max_lift_m, slip_m, ...
    frame = cell.render_frame("frontview", (240, 320))   # any camera, for videos

Action semantics of ``exec_actions(actions (N, 5), timestamps (N,))``: action ``i`` is the target
held over the one control period that ends at cell time ``timestamps[i]`` (so the controller's
``now + k * control_dt``, k = 1..N, plays a chunk back to back). The cell steps its physics through
each period before returning: a target stamped more than half a period before ``now()`` is
dropped (stale, counted in ``info()["n_stale_actions"]``); one stamped further ahead is preceded
by periods holding the previous target. Positions are clamped to the workspace box and rate limit
(``WorkspaceBox``), jaw values binarized at 0.5 (``bit`` form: pass 0/1). The tool orientation is
held top-down. Images are rendered at most once per control step, only for the requested cameras and only for
steps that ``get_obs`` returns (the rehang costs physics only).

The cell never decides when to grasp or rehang: it only executes targets and keeps score of what
physically happened (clamps, lift, slip, drop, hang) for ``info()``.
"""
from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import mujoco
import numpy as np

from ...common.config import dataclass_from_dict
from ...action import ActionSpaceConfig, RehangConfig, WorkspaceBox, binarize_jaws
from ..base import RGB_KEYS
from .carcass import CarcassEpisode, CarcassSpec, LEG_SIDES, leg_geometry, load_exemplar
from .dual_jaw_gripper import EYE_IN_HAND_CAMERA, JAW_SIDES
from .judge import ScoreConfig, StepFeatures, judge
from .mjcf import quat_to_mat_wxyz, yaw_quat_wxyz
from .perception import LegPerception, check_mode as check_perception_mode
from .perception import check_overrides as check_perception_overrides, resolve_perception
from .pneumatics import PneumaticJaw
from .randomization import SceneRandomizer, check_overrides, check_preset, resolve_randomization
from .ur10e import CELL_CONAFFINITY, GRIPPER_CONTYPE
from .task_env import SHACKLE_ENTRY_CLEARANCE_M, TABLE_TOP_Z_M, CellGeometry, ChicGraspEnv

CAMERA_KEYS = {"eye_in_hand_rgb": "gripper0_right_" + EYE_IN_HAND_CAMERA,
               "left_rgb": "left_cam", "right_rgb": "right_cam"}
ORACLE_KEYS = ("oracle_left_leg_pos", "oracle_right_leg_pos", "oracle_left_leg_from_tcp",
               "oracle_right_leg_from_tcp", "oracle_carcass_pos", "oracle_carcass_quat")


# Cell v3's rehang (cell v2: rest-to-rest segments, profile "segments", and RehangConfig's
# defaults for the rest; config/sim_preset/v2.yaml): one blended, time-optimal move under the
# UR10e's limits, measured in docs/results/fast_preset_5s_v2_amd_epyc_zen1_avx2/.
SIM_REHANG = dict(
    profile="timed",
    speed_scale=1.0,  # the limits themselves: 1 m/s TCP, 2 m/s^2 per axis
    swing_period_s=0.9,  # zero-vibration shaping against the hanging bird's swing ...
    swing_axes="xy",  # ... of its horizontal motion only: the rise keeps its own timing
    clear_z_m=0.6,  # straight up to here (the largest bird, 0.47 m long, 13 cm off the table), then one diagonal
    blend_m=0.3,  # the corner there
    entry_speed_mps=0.5,  # the slide into the slots (cell v2: 0.25 m/s, 0.3 m/s^2)
    entry_accel_mps2=0.8,  # its braking: 1.0 grazed the shackle bar in 2 of 90 dev birds
    entry_start_accel_mps2=1.6,  # its start, from rest in front of the slots
    hook_dwell_s=0.0,  # none measured as needed (dev screens): the release follows the set-down
    plan_margin=0.95,  # planned at 95 % of the limits (cell v2: 90 %), then checked at 100 %
)


@dataclass
class SimCellConfig:
    """Everything a simulated cell is built from (plain values: Hydra/YAML friendly)."""

    exemplar: str = "chi_1"  # name in config/carcass/ or a YAML path
    carcass_dir: str | None = None
    carcass_overrides: dict = field(default_factory=dict)  # CarcassSpec fields
    cameras: Sequence[str] = RGB_KEYS  # subset of eye_in_hand_rgb, left_rgb, right_rgb
    image_hw: Sequence[int] = (96, 96)
    n_obs_steps: int = 2
    control_hz: float = 10.0
    include_oracle: bool = True
    # per finger, valve open: from the jaw's cylinder and regulator (docs/grip_physics.md) unless set
    clamp_force_n: float | None = None
    cylinder_bore_mm: float = 20.0  # Airtac HFZ20
    supply_pressure_mpa: float = 0.6  # regulator at plant air, gauge: 61 N per finger (cell v2: 0.4, 41 N)
    jaw_spacing_m: float = 0.14
    osc_kp: float = 1000.0  # the OSC's stiffest: settles on a target in ~0.1 s (cell v2: 300, ~0.3 s)
    controller_decimation: int = 2  # OSC torques recomputed every k physics steps (2 ms each)
    # linear: the goal ramps from the previous target over the step, as the real cell's 250 Hz
    # servo interpolator does; step: each control step's target is the OSC's goal at once (cell v2)
    target_interpolation: str = "linear"
    # the floor keeps the pads' lower edges (16 mm below the TCP) off the table, which the stiff
    # servo would press on (cell v2: 5 mm)
    workspace_low_m: Sequence[float] = (0.3, -0.6, 0.016)
    workspace_high_m: Sequence[float] = (1.0, 0.6, 0.9)
    max_step_m: float = 0.12  # per control step: the timed rehang moves up to 0.1 m a 10 Hz step (cell v2: 0.05)
    shackle_pos_m: Sequence[float] = (0.35, -0.45, 0.75)  # TCP with the legs in the slots
    shackle_mouth_dir_x: float = 1.0  # slots open towards +x (the table) or -x
    carcass_nominal_xy_m: Sequence[float] = (0.85, 0.0)
    render_shadows: bool = False  # shadow maps cost more than the rest of a frame on a CPU renderer
    settle_s: float = 0.4  # carcass settling after reset, before t = 0
    contact_force_n: float = 0.5  # pad-leg normal force that counts as touching
    score: dict = field(default_factory=dict)  # ScoreConfig fields: every threshold of the judge
    randomization: str = "default"  # per-episode scene variation level: none | default | wide
    randomization_overrides: dict = field(default_factory=dict)  # RandomizationConfig keys, over the preset
    # what the oracle leg keys carry: oracle (exact, the default) | perceived (a keypoint detector's
    # noisy, late, sometimes held points; env/sim/perception.py, docs/perception.md)
    perception: str = "oracle"
    perception_overrides: dict = field(default_factory=dict)  # PerceptionConfig keys (used under perceived)
    rehang: dict = field(default_factory=dict)  # RehangConfig fields over the cell's (e.g. profile: timed)

    @classmethod
    def from_dict(cls, cfg: "dict | SimCellConfig | None") -> "SimCellConfig":
        if cfg is None:
            return cls()
        if isinstance(cfg, SimCellConfig):
            return cfg
        out = dataclass_from_dict(cls, cfg, "sim cell config")  # also Hydra/OmegaConf nodes
        out.cameras = tuple(out.cameras)
        bad = [c for c in out.cameras if c not in CAMERA_KEYS]
        if bad:
            raise ValueError(f"sim cell config key 'cameras': unknown camera(s) {', '.join(map(repr, bad))}; "
                             f"valid: {', '.join(CAMERA_KEYS)}")
        if len(tuple(out.image_hw)) != 2 or min(out.image_hw) < 8:
            raise ValueError(f"sim cell config key 'image_hw' must be [height, width] >= 8, got {out.image_hw}")
        out.score = dataclasses.asdict(ScoreConfig.from_dict(out.score))  # checked here, once
        check_preset(out.randomization, "sim cell config key 'randomization'")
        out.randomization_overrides = check_overrides(out.randomization_overrides,
                                                      "sim cell config key 'randomization_overrides'")
        check_perception_mode(out.perception, "sim cell config key 'perception'")
        out.perception_overrides = check_perception_overrides(out.perception_overrides,
                                                              "sim cell config key 'perception_overrides'")
        if out.target_interpolation not in ("step", "linear"):
            raise ValueError(f"sim cell config key 'target_interpolation' is {out.target_interpolation!r}; "
                             "use 'step' or 'linear'")
        if out.n_obs_steps < 1:
            raise ValueError("sim cell config key 'n_obs_steps' must be >= 1")
        if not 1.0 <= out.control_hz <= 100.0:
            raise ValueError(f"sim cell config key 'control_hz' must be in [1, 100], got {out.control_hz}")
        try:
            out.jaw_clamp_force_n()
        except ValueError as e:
            raise ValueError(f"sim cell config keys 'cylinder_bore_mm'/'supply_pressure_mpa': {e}") from None
        reh = out.rehang_config()
        if reh.profile == "timed" and reh.tcp_speed_mps * reh.speed_scale / out.control_hz > out.max_step_m:
            raise ValueError(
                f"sim cell config: rehang.profile=timed moves up to {reh.tcp_speed_mps * reh.speed_scale:g} "
                f"m/s, {reh.tcp_speed_mps * reh.speed_scale / out.control_hz:.3f} m per control step, but "
                f"max_step_m={out.max_step_m:g} caps every step; raise max_step_m (e.g. 0.12) or lower "
                "rehang.speed_scale")
        if out.clamp_force_n is not None and not out.clamp_force_n > 0:
            raise ValueError(f"sim cell config key 'clamp_force_n' must be > 0 N (or null), got {out.clamp_force_n}")
        return out

    def jaw_clamp_force_n(self) -> float:
        """Per-finger clamp force (N): ``clamp_force_n`` if set, else the pneumatic build's."""
        if self.clamp_force_n is not None:
            return float(self.clamp_force_n)
        return PneumaticJaw(self.cylinder_bore_mm, self.supply_pressure_mpa).force_per_finger_n

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

    def rehang_config(self) -> RehangConfig:
        """The 7-waypoint rehang for this cell's shackle: slots open towards the table (+x), so the
        legs go in horizontally along -x, the hocks clear of the slot plates, and are then set down
        on them before the jaws open (dropped from the entry height, a narrow bird's hock could
        bounce off a plate edge and fall through)."""
        entry_z = float(self.shackle_pos_m[2]) + SHACKLE_ENTRY_CLEARANCE_M
        base = dict(shackle_pos_m=tuple(self.shackle_pos_m), transfer_z_m=entry_z, entry="side",
                    approach_offset_m=(0.12 * self.shackle_mouth_dir_x, 0.0, 0.0),
                    hook_clearance_m=SHACKLE_ENTRY_CLEARANCE_M,
                    lift_m=0.12, withdraw_up_m=0.08, max_speed_mps=0.25, max_accel_mps2=0.3,
                    release_dwell_s=1.5, **SIM_REHANG)
        unknown = sorted(set(self.rehang) - {f.name for f in dataclasses.fields(RehangConfig)})
        if unknown:
            raise ValueError(f"sim cell config key 'rehang': unknown field(s) {unknown}; valid: "
                             f"{[f.name for f in dataclasses.fields(RehangConfig)]}")
        return RehangConfig(**{**base, **self.rehang})

    def action_space(self) -> ActionSpaceConfig:
        return ActionSpaceConfig(tuple(self.workspace_low_m), tuple(self.workspace_high_m), self.max_step_m,
                                 self.rehang_config())


def make_sim_cell(cfg: "dict | SimCellConfig | None" = None, **overrides) -> "ChicGraspSimCell":
    """Build a cell from a plain dict (Hydra ``task.env``), a ``SimCellConfig`` or keywords."""
    if overrides:
        base = SimCellConfig.from_dict(cfg).to_dict()
        base.update(overrides)
        cfg = base
    return ChicGraspSimCell(SimCellConfig.from_dict(cfg))


class _Renderer:
    """One ``mujoco.Renderer`` per image size, reused; reflections and skybox off."""

    def __init__(self, model, shadows: bool, msaa_samples: int = 0):
        self.model = model
        self.shadows = shadows
        self.msaa_samples = msaa_samples
        self._by_hw: dict[tuple[int, int], mujoco.Renderer] = {}
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[1] = 1  # visible primitives (as robosuite's default camera path)
        self.option.sitegroup[:] = 0

    def _get(self, hw):
        hw = (int(hw[0]), int(hw[1]))
        r = self._by_hw.get(hw)
        if r is None:
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, hw[1])
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, hw[0])
            samples = self.model.vis.quality.offsamples
            self.model.vis.quality.offsamples = self.msaa_samples  # small learning images need no MSAA
            try:
                r = mujoco.Renderer(self.model, hw[0], hw[1])
            finally:
                self.model.vis.quality.offsamples = samples
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
            self._by_hw[hw] = r
        return r

    def render(self, data, camera: str, hw) -> np.ndarray:
        r = self._get(hw)
        r.update_scene(data, camera=camera, scene_option=self.option)
        return r.render()  # (H, W, 3) uint8, upright

    def close(self):
        for r in self._by_hw.values():
            r.close()
        self._by_hw.clear()


class ChicGraspSimCell:
    """The simulated cell (see the module docstring for the protocol semantics)."""

    def __init__(self, cfg: SimCellConfig):
        self.cfg = cfg
        self.control_dt_s = 1.0 / cfg.control_hz
        self.rehang_config = cfg.rehang_config()
        self.box: WorkspaceBox = cfg.action_space().box()
        self._env: ChicGraspEnv | None = None
        self._renderer: _Renderer | None = None
        self.score_config = ScoreConfig.from_dict(cfg.score)
        self._nominal_clamp_force_n = cfg.jaw_clamp_force_n()  # per finger; reset may set one episode's
        self._clamp_force_n = self._nominal_clamp_force_n
        self._build(cfg.exemplar)
        self._rng = np.random.default_rng()
        # perceived leg points: a generator of their own, so every other draw of a seed is unchanged
        self._perception = (LegPerception(resolve_perception(cfg.perception_overrides), LEG_SIDES)
                            if cfg.perception == "perceived" and cfg.include_oracle else None)
        self._history: collections.deque = collections.deque(maxlen=cfg.n_obs_steps)
        self._t = 0.0
        self._episode: CarcassEpisode | None = None
        self._seed = None
        self._steps: list[StepFeatures] = []  # what physically happened, one per control step
        self._unstable: str | None = None
        self._hock_rest_z: dict[str, float] = {}
        self._hang_detail: dict = {}
        self._n_stale = self._n_steps = 0
        self._applied_log: list[tuple[float, float, float]] = []
        self._target = np.concatenate([self._home_pos, [0.0, 0.0]])

    # ------------------------------------------------------------------ construction
    def _build(self, exemplar: str):
        cfg = self.cfg
        self.spec: CarcassSpec = load_exemplar(exemplar, cfg.carcass_dir, cfg.carcass_overrides)
        self.exemplar = self.spec.name
        geom = CellGeometry(carcass_nominal_xy_m=tuple(cfg.carcass_nominal_xy_m),
                            shackle_pos_m=tuple(cfg.shackle_pos_m), shackle_mouth_dir_x=cfg.shackle_mouth_dir_x)
        if self._env is not None:
            self.close()
        self._env = env = ChicGraspEnv(self.spec, geom, control_freq=cfg.control_hz, osc_kp=cfg.osc_kp,
                                       controller_decimation=cfg.controller_decimation,
                                       target_interpolation=cfg.target_interpolation)
        self.model = env.sim.model._model
        self.data = env.sim.data._data
        self._renderer = _Renderer(self.model, cfg.render_shadows)
        self._scratch = mujoco.MjData(self.model)
        m = self.model
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        OBJ = mujoco.mjtObj
        self._base = env.base_pos_world
        self._rotvec = env.tool_down_rotvec()
        self._grip_site = env.robots[0].eef_site_id["right"]
        self._arm_qpos_idx = np.array(env.robots[0]._ref_joint_pos_indexes)
        self._carcass_body = name(OBJ.mjOBJ_BODY, "carcass")
        self._carcass_qadr = m.jnt_qposadr[name(OBJ.mjOBJ_JOINT, "carcass_root")]
        self._carcass_dadr = m.jnt_dofadr[name(OBJ.mjOBJ_JOINT, "carcass_root")]
        self._carcass_bodies = [b for b in range(m.nbody) if self._root_of(b) == self._carcass_body]
        self._nominal_mass = m.body_mass[self._carcass_bodies].copy()
        self._nominal_inertia = m.body_inertia[self._carcass_bodies].copy()
        self._grasp_site = {s: name(OBJ.mjOBJ_SITE, f"carcass_{s}_grasp") for s in LEG_SIDES}
        self._slot_site = {s: name(OBJ.mjOBJ_SITE, f"shackle_{s}_slot") for s in LEG_SIDES}
        self._jaw_site = {j: name(OBJ.mjOBJ_SITE, f"gripper0_right_{j}_jaw_centre") for j in JAW_SIDES}
        self._splay = {s: name(OBJ.mjOBJ_JOINT, f"carcass_{s}_hip_splay") for s in LEG_SIDES}
        self._hip_pitch = {s: name(OBJ.mjOBJ_JOINT, f"carcass_{s}_hip_pitch") for s in LEG_SIDES}
        self._knee = {s: name(OBJ.mjOBJ_JOINT, f"carcass_{s}_knee") for s in LEG_SIDES}
        self._leg_geoms = {s: {name(OBJ.mjOBJ_GEOM, f"carcass_{s}_{p}") for p in ("thigh", "drumstick", "shank", "hock")}
                           for s in LEG_SIDES}
        self._carcass_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in self._carcass_bodies}
        self._finger_geoms = {}
        self._pad_geoms = []
        for j in JAW_SIDES:
            for f in ("outer", "inner"):
                body = name(OBJ.mjOBJ_BODY, f"gripper0_right_{j}_{f}_pad")
                fb = name(OBJ.mjOBJ_BODY, f"gripper0_right_{j}_{f}_finger")
                gs = {g for g in range(m.ngeom) if m.geom_bodyid[g] in (body, fb)}
                self._finger_geoms[(j, f)] = gs
                self._pad_geoms += [g for g in gs if m.geom_bodyid[g] == body]
        self._gripper_geoms = {g for g in range(m.ngeom)
                               if mujoco.mj_id2name(m, OBJ.mjOBJ_BODY, m.geom_bodyid[g]).startswith("gripper0_")}
        self._table_geom = name(OBJ.mjOBJ_GEOM, "table_top")
        self._floor_geom = name(OBJ.mjOBJ_GEOM, "floor")
        self._shackle_geoms = {g for g in range(m.ngeom)
                               if mujoco.mj_id2name(m, OBJ.mjOBJ_BODY, m.geom_bodyid[g]) == "shackle"}
        self._world_geoms = {self._table_geom, self._floor_geom} | self._shackle_geoms
        # collision classes: the arm's links, the gripper's body (adapter, beam, cylinders, camera
        # holder) and its fingers; the judge's `collision` is one of them pressing on the cell
        self._arm_geoms = {g for g in range(m.ngeom) if self._root_of(m.geom_bodyid[g]) != self._carcass_body
                           and (mujoco.mj_id2name(m, OBJ.mjOBJ_BODY, m.geom_bodyid[g]) or "").startswith("robot0_")
                           and m.geom_contype[g] | m.geom_conaffinity[g]}
        for g in self._gripper_geoms:  # arm and gripper never touch each other (see ur10e.py)
            if m.geom_contype[g] or m.geom_conaffinity[g]:
                m.geom_contype[g], m.geom_conaffinity[g] = GRIPPER_CONTYPE, CELL_CONAFFINITY
        fingers = set().union(*self._finger_geoms.values())
        self._gripper_body_geoms = self._gripper_geoms - fingers
        self._torso_geoms = self._carcass_geoms - set().union(*self._leg_geoms.values())
        self._geom_name = lambda g: mujoco.mj_id2name(m, OBJ.mjOBJ_GEOM, g) or f"geom{g}"  # noqa: E731
        self._jaw_act = [name(OBJ.mjOBJ_ACTUATOR, f"gripper0_right_{j}_jaw_valve") for j in JAW_SIDES]
        self._jaw_body = {j: name(OBJ.mjOBJ_BODY, f"gripper0_right_{j}_outer_finger") for j in JAW_SIDES}
        self._nominal_jaw_y = {j: [m.body_pos[name(OBJ.mjOBJ_BODY, f"gripper0_right_{j}_{f}_finger")].copy()
                                   for f in ("outer", "inner")] for j in JAW_SIDES}
        rcfg = resolve_randomization(cfg.randomization, self.spec.randomization, cfg.randomization_overrides,
                                     bird_source=self.spec.name)
        self._scene = SceneRandomizer(m, self.spec, rcfg, cfg.randomization)  # per compiled model
        self._apply_gripper_params()
        self._home_pos = self._eef_pos_base()

    def _root_of(self, b: int) -> int:
        m = self.model
        while m.body_parentid[b] != 0 and b != self._carcass_body:
            b = m.body_parentid[b]
        return b

    def _apply_gripper_params(self):
        m, cfg = self.model, self.cfg
        for a in self._jaw_act:
            m.actuator_gear[a, 0] = self._clamp_force_n
        # jaw spacing: move both finger bodies of each jaw (nominal build: 140 mm)
        delta = (cfg.jaw_spacing_m - 0.14) / 2
        for j, sgn in (("left", 1.0), ("right", -1.0)):
            for f, p0 in zip(("outer", "inner"), self._nominal_jaw_y[j]):
                b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"gripper0_right_{j}_{f}_finger")
                m.body_pos[b] = p0 + np.array([0.0, sgn * delta, 0.0])

    # ------------------------------------------------------------------ Cell protocol
    def now(self) -> float:
        return self._t

    def reset(self, seed: int | None = None, **options: Any) -> dict[str, np.ndarray]:
        """New episode. Options: ``exemplar`` (rebuilds if different), ``carcass`` (pin any
        per-episode variable, e.g. ``{"pad_friction": 0.1}``), ``clamp_force_n``."""
        unknown = sorted(set(options) - {"exemplar", "carcass", "clamp_force_n"})
        if unknown:
            raise ValueError(f"sim cell reset: unknown option(s) {', '.join(unknown)}; valid: exemplar, carcass, "
                             "clamp_force_n")
        ex = options.get("exemplar")
        if ex is not None and ex != self.exemplar:
            self._build(ex)
        self._clamp_force_n = float(options.get("clamp_force_n", self._nominal_clamp_force_n))  # this episode only
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        if self._perception is not None:
            self._perception.reset(seed)
        env = self._env
        env.reset()
        self._apply_gripper_params()
        self._episode = ep = self._scene.sample(self._rng, options.get("carcass"))
        self._place_carcass(ep)
        self._target = np.concatenate([self._home_pos, [0.0, 0.0]])
        self._steps = []
        self._unstable = None
        self._hang_detail = {}
        self._badqacc_seen = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self._n_stale = 0
        self._n_steps = 0
        self._applied_log: list[tuple[float, float, float]] = []
        self.box.report = type(self.box.report)()
        for _ in range(max(1, int(round(self.cfg.settle_s / self.control_dt_s)))):
            self._step_physics(self._target)
        self._t = 0.0
        self._hock_rest_z = {s: float(self.data.site_xpos[self._grasp_site[s]][2]) for s in LEG_SIDES}
        self._history.clear()
        self._record_frame()
        return self.get_obs()

    def get_obs(self) -> dict[str, np.ndarray]:
        frames = list(self._history)
        for f in frames:
            self._render_images(f)
        while len(frames) < self.cfg.n_obs_steps:
            frames.insert(0, frames[0])
        return {k: np.stack([f[k] for f in frames]) for k in frames[-1] if not k.startswith("_")}

    def exec_actions(self, actions: np.ndarray, timestamps: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, 5)
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(actions) != len(timestamps):
            raise ValueError(f"exec_actions got {len(actions)} actions but {len(timestamps)} timestamps")
        half = 0.5 * self.control_dt_s
        for a, t in zip(actions, timestamps):
            if t < self._t + half - self.control_dt_s:  # its period is already over
                self._n_stale += 1
                continue
            while self._t + self.control_dt_s < t - half + 1e-9:  # hold the previous target
                self._control_step(self._target)
            self._control_step(self.box.clamp_action(a, self._target[:3]))

    def wait_until(self, t_s: float) -> None:
        while self._t < t_s - 1e-9:
            self._control_step(self._target)

    def info(self) -> dict[str, Any]:
        v = self.verdict()
        return dict(
            success=v.success, failure_reason=v.reason, exemplar=self.exemplar, seed=self._seed,
            **v.summary, hang=self._hang_detail, sim_time_s=self._t, n_control_steps=self._n_steps,
            n_stale_actions=self._n_stale, workspace_clamps=self.box.report.as_dict(),
            carcass_episode=self._episode.to_dict() if self._episode else None,
            clamp_force_n=self._clamp_force_n,
            perception=self._perception.summary() if self._perception is not None else dict(mode="oracle"),
            pad_friction_x_force_n=(self._episode.pad_friction * self._clamp_force_n) if self._episode else None,
        )

    def verdict(self):
        """The judge's ``Verdict`` on this episode so far (``judge.judge`` over ``step_features``)."""
        return judge(self._steps, self.score_config)

    @property
    def step_features(self) -> list[StepFeatures]:
        """The per-step physics features the judge reads (one per control step since reset)."""
        return list(self._steps)

    # ------------------------------------------------------------------ extras
    def render_frame(self, camera: str, hw: Sequence[int] | None = None) -> np.ndarray:
        """An image of any camera (obs key or MuJoCo camera name, e.g. ``frontview``) for videos."""
        cam = CAMERA_KEYS.get(camera, camera)
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
            names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)]
            raise ValueError(f"unknown camera {camera!r}; valid: {', '.join(list(CAMERA_KEYS) + names)}")
        return self._renderer.render(self.data, cam, hw or self.cfg.image_hw)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None

    @property
    def jaw_timeline(self) -> np.ndarray:
        """(N, 3) [t, applied g_L, applied g_R] of this episode, one row per control step."""
        return np.asarray(self._applied_log, dtype=np.float64).reshape(-1, 3)

    @property
    def carcass_episode(self) -> CarcassEpisode | None:
        return self._episode

    # ------------------------------------------------------------------ internals
    def _eef_pos_base(self) -> np.ndarray:
        return self.data.site_xpos[self._grip_site] - self._base

    def _place_carcass(self, ep: CarcassEpisode):
        m, d, spec = self.model, self.data, self.spec
        scale = ep.mass_scale
        m.body_mass[self._carcass_bodies] = self._nominal_mass * scale
        m.body_inertia[self._carcass_bodies] = self._nominal_inertia * scale
        for g in self._pad_geoms:
            m.geom_friction[g, 0] = ep.pad_friction
        # leg posture: each hip's splay rest angle moves its hock outwards by leg_out_m; hip pitch and
        # knee rest angles bend the leg (set as spring rest and start angle: the settle does the rest)
        for i, (s, sgn) in enumerate((("left", -1.0), ("right", 1.0))):
            g = leg_geometry(spec, s)
            L = float(np.linalg.norm((g["hock"] - g["hip"])[:2]))
            rest = {self._splay[s]: sgn * math.asin(np.clip(ep.leg_out_m[i] / L, -0.5, 0.5)),
                    self._hip_pitch[s]: ep.hip_pitch_rad[i], self._knee[s]: ep.knee_rad[i]}
            for j, ang in rest.items():
                d.qpos[m.jnt_qposadr[j]] = ang
                m.qpos_spring[m.jnt_qposadr[j]] = ang
        self._scene.apply_visual(ep.scene)  # the look: nominal restored first, then this episode's
        cx, cy = self.cfg.carcass_nominal_xy_m
        pos = np.array([cx + ep.offset_xy_m[0], cy + ep.offset_xy_m[1], 0.002]) + self._base
        q = self._carcass_qadr
        d.qpos[q:q + 3] = pos
        d.qpos[q + 3:q + 7] = yaw_quat_wxyz(ep.yaw_rad)
        d.qvel[self._carcass_dadr:self._carcass_dadr + 6] = 0.0
        mujoco.mj_forward(m, d)

    def _env_action(self, target: np.ndarray) -> np.ndarray:
        return np.concatenate([target[:3], self._rotvec, target[3:5]])

    def _step_physics(self, target: np.ndarray):
        self._env.step(self._env_action(target))

    def _control_step(self, target: np.ndarray):
        if self._unstable:  # frozen: nothing sensible to simulate any more
            self._t += self.control_dt_s
            self._record_frame()
            return
        self._target = np.asarray(target, dtype=np.float64).copy()
        try:
            self._step_physics(self._target)
        except Exception as e:  # MuJoCo/robosuite blow-ups surface as exceptions or NaNs
            self._mark_unstable(f"{type(e).__name__}: {e}")
        self._t += self.control_dt_s
        self._n_steps += 1
        self._check_stability()
        self._record_features()
        self._record_frame()

    def _mark_unstable(self, why: str):
        if not self._unstable:
            self._unstable = why

    def _check_stability(self):
        d = self.data
        # MuJoCo resets the data itself on a diverging step and only counts a warning: catch that
        bad = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if bad > self._badqacc_seen:
            self._badqacc_seen = bad
            self._mark_unstable("MuJoCo diverged (bad qacc) and reset the state")
        elif not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            self._mark_unstable("non-finite state")
        elif np.max(np.abs(d.qvel)) > 200.0:
            self._mark_unstable(f"joint speed {np.max(np.abs(d.qvel)):.0f} (explosion)")
        elif np.linalg.norm(d.qpos[self._carcass_qadr:self._carcass_qadr + 3] - self._base) > 3.0:
            self._mark_unstable("carcass left the cell")

    def _applied_jaws(self) -> np.ndarray:
        """Valve state after the pneumatic lag (what the Arduino would report): 1 = closed."""
        act = self.data.act[self.model.actuator_actadr[self._jaw_act]]
        return (act > 0.0).astype(np.float32)

    def _contacts(self):
        """One pass over the contacts: {(jaw, finger): legs touched}, whether the gripper touches
        the carcass, the carcass's supports, and the strongest forbidden contact (a collision)."""
        m, d = self.model, self.data
        touch = {k: set() for k in self._finger_geoms}
        gripper_touch = False
        on_table = on_floor = on_shackle = False
        collision, worst = None, self.score_config.collision_force_n
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom1, c.geom2
            if g1 in self._carcass_geoms:
                cg, other = g1, g2
            elif g2 in self._carcass_geoms:
                cg, other = g2, g1
            else:
                cg, other = None, None
            if cg is not None and other in self._carcass_geoms:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            force = float(f6[0])
            # forbidden: an arm link on anything; any part of the gripper on the table, the shackle or
            # the torso; its body (not the fingers, whose job it is) on the legs
            for a, b in ((g1, g2), (g2, g1)):
                if force <= worst:
                    break
                if a in self._arm_geoms or (a in self._gripper_geoms and (
                        b in self._world_geoms or b in self._torso_geoms
                        or (a in self._gripper_body_geoms and b in self._carcass_geoms))):
                    collision, worst = f"{self._geom_name(a)} hit {self._geom_name(b)} ({force:.0f} N)", force
            if cg is None or force < self.cfg.contact_force_n:
                continue
            if other in self._gripper_geoms:
                gripper_touch = True
                for k, gs in self._finger_geoms.items():
                    if other in gs:
                        for s in LEG_SIDES:
                            if cg in self._leg_geoms[s]:
                                touch[k].add(s)
            elif other == self._table_geom:
                on_table = True
            elif other == self._floor_geom:
                on_floor = True
            elif other in self._shackle_geoms:
                on_shackle = True
        return touch, gripper_touch, on_table, on_floor, on_shackle, collision

    def _record_features(self):
        """This step's ``StepFeatures`` for the judge (and the applied-jaw timeline)."""
        d = self.data
        if self._unstable:
            self._steps.append(StepFeatures(t=self._t, unstable=self._unstable))
            return
        applied = self._applied_jaws()
        self._applied_log.append((self._t, float(applied[0]), float(applied[1])))
        commanded = tuple(bool(c) for c in self._target[3:5] > 0.5)
        touch, gripper_touch, on_table, on_floor, on_shackle, collision = self._contacts()
        clamped = {}  # leg -> jaw holding it between both fingers
        for ji, j in enumerate(JAW_SIDES):
            if commanded[ji]:
                for leg in touch[(j, "outer")] & touch[(j, "inner")]:
                    clamped[leg] = j
        hock = {leg: d.site_xpos[self._grasp_site[leg]].copy() for leg in LEG_SIDES}
        R = d.site_xmat[self._grip_site].reshape(3, 3)
        in_jaw, offset = {}, {}
        # up the leg = the carcass's +x (its legs point along -x): lateral misalignment is not height
        up_leg = d.xmat[self._carcass_body].reshape(3, 3)[:, 0]
        for leg, j in clamped.items():
            centre = d.site_xpos[self._jaw_site[j]]
            in_jaw[leg] = R.T @ (hock[leg] - centre)
            offset[leg] = float(np.dot(centre - hock[leg], up_leg))
        hang_ok, self._hang_detail = self._hang_state(gripper_touch, on_table, on_floor, on_shackle)
        self._steps.append(StepFeatures(
            t=self._t, commanded=commanded, clamped=clamped,
            lift_m={leg: float(hock[leg][2] - self._hock_rest_z[leg]) for leg in LEG_SIDES},
            hock_in_jaw=in_jaw, grasp_offset_m=offset,
            hock_to_jaw_m={leg: float(np.linalg.norm(hock[leg] - d.site_xpos[self._jaw_site[leg]]))
                           for leg in LEG_SIDES},
            tilt_deg=math.degrees(math.acos(float(np.clip(-R[2, 2], -1.0, 1.0)))),
            collision=collision, hang_ok=hang_ok))

    def _hang_state(self, gripper_touch, on_table, on_floor, on_shackle):
        d = self.data
        detail = {}
        ok = on_shackle and not gripper_touch and not on_table and not on_floor
        for leg in LEG_SIDES:
            off = d.site_xpos[self._grasp_site[leg]] - d.site_xpos[self._slot_site[leg]]
            detail[f"{leg}_hock_from_slot_m"] = [float(v) for v in off]
            # hock resting on its slot plate: inside the channel (it may sit anywhere along it)
            ok &= bool(abs(off[0]) < 0.05 and abs(off[1]) < 0.02 and -0.005 < off[2] < 0.03)
        v = np.linalg.norm(d.qvel[self._carcass_dadr:self._carcass_dadr + 3])
        detail["carcass_speed_mps"] = float(v)  # a bird still swinging on the shackle is hung
        detail["on_shackle"], detail["gripper_touch"] = bool(on_shackle), bool(gripper_touch)
        return bool(ok), detail

    def _record_frame(self):
        """Low-dim state now; images lazily (``_render_images``) for frames someone observes, so
        steps nobody looks at (the rehang, held waits) cost physics only."""
        d, cfg = self.data, self.cfg
        frame = {}
        frame["robot_joint_pos"] = d.qpos[self._arm_qpos_idx].astype(np.float32)
        eef = self._eef_pos_base()
        frame["robot_eef_pos"] = eef.astype(np.float32)
        frame["jaw_state"] = self._applied_jaws()
        if cfg.include_oracle:
            legs = {leg: d.site_xpos[self._grasp_site[leg]] - self._base for leg in LEG_SIDES}
            if self._perception is not None:  # a detector's points; the TCP stays the true one
                for leg in LEG_SIDES:  # the truth stays for the scripted expert (an operator sees
                    frame[f"true_{leg}_leg_pos"] = legs[leg].astype(np.float32)  # the real bird)
                legs = self._perception.observe(legs)
            for leg in LEG_SIDES:
                p = legs[leg]
                frame[f"oracle_{leg}_leg_pos"] = p.astype(np.float32)
                # the same point seen from the TCP (base-frame axes): what a grasp-point detector on
                # the eye-in-hand camera would report; low-dim policies need mm precision here
                frame[f"oracle_{leg}_leg_from_tcp"] = (p - eef).astype(np.float32)
            frame["oracle_carcass_pos"] = (d.xpos[self._carcass_body] - self._base).astype(np.float32)
            frame["oracle_carcass_quat"] = d.xquat[self._carcass_body].astype(np.float32)
        frame["timestamp"] = np.float64(self._t)
        if cfg.cameras:
            frame["_qpos"] = d.qpos.copy()
            frame["_live"] = True  # still the current state: render from self.data directly
            if self._history and "_qpos" in self._history[-1]:
                self._history[-1]["_live"] = False
        self._history.append(frame)

    def _render_images(self, frame: dict):
        if "_qpos" not in frame:
            return
        if frame["_live"]:
            data = self.data
        else:  # an earlier step of the history: pose a scratch copy (kinematics only)
            data = self._scratch
            data.qpos[:] = frame["_qpos"]
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_camlight(self.model, data)
        for key in self.cfg.cameras:
            frame[key] = self._renderer.render(data, CAMERA_KEYS[key], self.cfg.image_hw)
        del frame["_qpos"], frame["_live"]
