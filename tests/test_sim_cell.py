"""The simulated ChicGrasp cell: models, protocol shapes, physics outcomes, determinism, config errors."""
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from diffusion_policy.action import RehangConfig
from diffusion_policy.control.hybrid import EpisodeResult, HybridController
from diffusion_policy.control.scripted_expert import ScriptedExpert
from diffusion_policy.env.base import FAILURE_REASONS, Cell, LOWDIM_KEYS
from diffusion_policy.env.sim import list_exemplars, load_exemplar, make_sim_cell
from diffusion_policy.env.sim.presets import merge_cell, preset_settings
from diffusion_policy.env.sim.carcass import carcass_mjcf
from diffusion_policy.env.sim.dual_jaw_gripper import DualJawPneumaticGripper, dual_jaw_gripper_mjcf
from diffusion_policy.env.sim.ur10e import forward_kinematics, ur10e_mjcf


@pytest.fixture(scope="module")
def cell():
    c = make_sim_cell({"exemplar": "chi_1", "cameras": ["eye_in_hand_rgb", "left_rgb", "right_rgb"],
                       "image_hw": [64, 64], "n_obs_steps": 2})
    yield c
    c.close()


def test_models_compile_and_arm_matches_dh():
    for xml in (ur10e_mjcf(), dual_jaw_gripper_mjcf()):
        mujoco.MjModel.from_xml_string(xml)
    for name in ("chi_1", "chi_2", "chi_3"):
        spec = load_exemplar(name)
        m = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{carcass_mjcf(spec)}</worldbody></mujoco>")
        assert 1.5 <= m.body_mass.sum() <= 2.5, name  # the 1.5-2.5 kg birds
    m = mujoco.MjModel.from_xml_string(ur10e_mjcf())
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "right_hand")
    for _ in range(5):
        q = rng.uniform(-3, 3, 6)
        d.qpos[:6] = q
        mujoco.mj_forward(m, d)
        T = forward_kinematics(q)
        np.testing.assert_allclose(d.xpos[flange], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(d.xmat[flange].reshape(3, 3), T[:3, :3], atol=1e-6)
    assert abs(m.body_mass.sum() - 33.1) < 0.5  # published UR10e link masses (+ base)


def test_gripper_binarizes_each_jaw():
    g = DualJawPneumaticGripper()
    np.testing.assert_array_equal(g.format_action([1.0, 0.0]), [1.0, -1.0])
    np.testing.assert_array_equal(g.format_action([0.2, 0.9]), [-1.0, 1.0])


def test_reset_and_step_shapes_dtypes(cell):
    assert isinstance(cell, Cell)
    obs = cell.reset(seed=1)
    for k in ("eye_in_hand_rgb", "left_rgb", "right_rgb"):
        assert obs[k].shape == (2, 64, 64, 3) and obs[k].dtype == np.uint8
        assert obs[k][-1].std() > 5  # a real picture, not a blank buffer
    for k, dim in LOWDIM_KEYS.items():
        assert obs[k].shape == (2, dim) and obs[k].dtype == np.float32
    for k in ("oracle_left_leg_pos", "oracle_right_leg_pos", "oracle_carcass_pos"):
        assert obs[k].shape == (2, 3)
    assert obs["timestamp"].shape == (2,) and obs["timestamp"][-1] == 0.0
    # left leg is the +y one, both lie on the table about 140 mm apart
    spacing = obs["oracle_left_leg_pos"][-1][1] - obs["oracle_right_leg_pos"][-1][1]
    assert 0.11 < spacing < 0.17
    start = obs["robot_eef_pos"][-1].astype(float)
    target = start + [0.0, 0.03, -0.05]
    acts = np.tile(np.concatenate([target, [0, 1]]), (10, 1))
    cell.exec_actions(acts, cell.now() + cell.control_dt_s * np.arange(1, 11))
    obs = cell.get_obs()
    assert obs["timestamp"][-1] == pytest.approx(1.0)
    np.testing.assert_allclose(obs["robot_eef_pos"][-1], target, atol=0.005)
    np.testing.assert_array_equal(obs["jaw_state"][-1], [0, 1])  # right closed, left open


def test_exec_actions_drops_stale_and_waits_for_future(cell):
    cell.reset(seed=2)
    p = cell.get_obs()["robot_eef_pos"][-1].astype(float)
    a = np.concatenate([p, [0, 0]])
    cell.exec_actions(np.stack([a, a]), np.array([-1.0, 0.1]))  # the first is long past
    assert cell.info()["n_stale_actions"] == 1 and cell.now() == pytest.approx(0.1)
    cell.exec_actions(a[None], np.array([0.5]))  # future: hold until then
    assert cell.now() == pytest.approx(0.5)


def test_scripted_episode_succeeds():
    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    r = HybridController(cell).run_episode(ScriptedExpert("expert", seed=0), seed=0)
    assert r.success, r.info
    assert r.failure_reason is None and r.stable_grasp
    assert r.info["max_lift_m"] >= 0.05 and r.info["hung"]
    # staggered jaws: the right jaw closed first
    cj = np.array(r.commanded_jaws)
    t_right = cj[np.argmax(cj[:, 2] > 0.5), 0]
    t_left = cj[np.argmax(cj[:, 1] > 0.5), 0]
    assert t_right < t_left
    json.dumps(r.to_dict())
    cell.close()


@pytest.mark.parametrize("exemplar,seed", [("chi_2", 100033), ("heldout_2", 100030), ("chi_3", 100031)])
def test_rehang_hangs_narrow_and_wide_birds(exemplar, seed):
    """Narrow-hipped birds hang with their shanks sloping inwards, wide ones nearly straight: the
    slots must catch both, and the hocks are set down on the plates, not dropped. The first two
    seeds failed (not hung: the jaws opened with a shank caught on the slot mouth, and the hock fell
    off) before the arm waited at the hook, the legs were set down, the slots moved inside the jaw
    lines and the mouth lost its lip; the third fails when the slots move too far in. On cell v2's
    settings (``--preset v2``), where the seeds were found: the slow segments set each bird down
    at rest, so what decides is the slots' geometry (cell v3's default rehang: test_cycle_time)."""
    v2_cell, v2_expert = preset_settings("v2")
    cell = make_sim_cell(merge_cell(v2_cell, {"exemplar": exemplar, "cameras": []}))
    try:
        r = HybridController(cell).run_episode(ScriptedExpert("expert", seed=seed, **v2_expert),
                                               seed=seed)
    finally:
        cell.close()
    assert r.success, (r.failure_reason, r.info.get("hang"))
    for leg in ("left", "right"):
        off = r.info["hang"][f"{leg}_hock_from_slot_m"]
        assert abs(off[1]) < 0.01 and 0.0 < off[2] < 0.02, (leg, off)  # resting over its slot


def test_shackle_mouth_is_no_narrower_than_its_slot():
    """The flared mouth funnels a shank into the slot; no part of it may reach into the channel
    (a 0.8 mm lip there caught shanks that the slot itself would have let in)."""
    from diffusion_policy.env.sim.task_env import SHACKLE_SLOT_HALF_WIDTH_M as w

    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    try:
        m, d = cell.model, cell.data
        mujoco.mj_forward(m, d)
        for side in ("left", "right"):
            slot = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"shackle_{side}_slot")]
            gaps = []
            for part in ("prong0", "prong1", "flare0", "flare1"):
                g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"shackle_{side}_{part}")
                R, h = d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
                corners = [d.geom_xpos[g] + R @ (np.array([i, j, 0]) * h) for i in (-1, 1) for j in (-1, 1)]
                gaps.append(min(abs(c[1] - slot[1]) for c in corners))
            np.testing.assert_allclose(min(gaps), w, atol=1e-6)  # the prong edges set the width
    finally:
        cell.close()


def test_slip_scenario_fails():
    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    r = HybridController(cell).run_episode(ScriptedExpert("expert", seed=0), seed=0,
                                           reset_options={"carcass": {"pad_friction": 0.08}})
    assert not r.success
    assert r.failure_reason in ("slip_during_lift", "dropped_in_transfer")
    assert r.info["pad_friction_x_force_n"] < 5
    cell.close()


def test_same_seed_same_episode():
    cell = make_sim_cell({"exemplar": "chi_2", "cameras": ["left_rgb"], "image_hw": [32, 32]})
    ctrl = HybridController(cell, max_pick_time_s=3.0, settle_s=0.2)
    frames = []
    runs = [ctrl.run_episode(ScriptedExpert("expert", seed=5), seed=5,
                             on_step=lambda o, a: frames.append(o["left_rgb"][-1].copy())) for _ in range(2)]
    a, b = (r.to_dict() for r in runs)
    for k in ("wall_time_s",):
        a.pop(k), b.pop(k)
    assert a == b
    n = len(frames) // 2
    np.testing.assert_array_equal(np.stack(frames[:n]), np.stack(frames[n:]))
    other = ctrl.run_episode(ScriptedExpert("expert", seed=6), seed=6)
    assert other.info["carcass_episode"] != runs[0].info["carcass_episode"]
    cell.close()


def test_bad_config_is_one_clear_error():
    with pytest.raises(ValueError, match=r"unknown carcass exemplar 'chi_9'.*chi_1, chi_2, chi_3"):
        make_sim_cell({"exemplar": "chi_9"})
    with pytest.raises(ValueError, match=r"'cameras'.*'top_rgb'.*valid: eye_in_hand_rgb, left_rgb, right_rgb"):
        make_sim_cell({"cameras": ["top_rgb"]})
    with pytest.raises(ValueError, match=r"unknown key\(s\) camera_names"):
        make_sim_cell({"camera_names": ["left_rgb"]})


def test_config_from_hydra_dictconfig():
    from omegaconf import OmegaConf
    from diffusion_policy.env.sim import SimCellConfig
    cfg = SimCellConfig.from_dict(OmegaConf.create({"exemplar": "chi_3", "cameras": ["left_rgb"],
                                                    "image_hw": [84, 84], "carcass_overrides": {"mass_kg": 2.2}}))
    assert cfg.cameras == ("left_rgb",) and list(cfg.image_hw) == [84, 84]
    assert load_exemplar(cfg.exemplar, overrides=cfg.carcass_overrides).mass_kg == 2.2


def test_exemplars_differ_and_heldout_exists():
    names = list_exemplars()
    assert {"chi_1", "chi_2", "chi_3"} <= set(names) and any(n.startswith("heldout") for n in names)
    specs = [load_exemplar(n) for n in ("chi_1", "chi_2", "chi_3")]
    for attr in ("mass_kg", "leg_spacing_m", "torso_half_size_m", "pad_friction_range"):
        assert len({str(getattr(s, attr)) for s in specs}) > 1, attr


def test_failure_reasons_are_protocol_reasons():
    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    cell.reset(seed=0)
    assert cell.info()["failure_reason"] in FAILURE_REASONS
    assert isinstance(cell.rehang_config, RehangConfig)
    cell.close()


def test_exploding_state_is_unstable_physics():
    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    obs = cell.reset(seed=0)
    cell.data.qvel[cell._carcass_dadr:cell._carcass_dadr + 3] = [0.0, 0.0, 1e9]  # a kick no solver survives
    a = np.concatenate([obs["robot_eef_pos"][-1], [0, 0]])
    cell.exec_actions(np.tile(a, (3, 1)), cell.now() + cell.control_dt_s * np.arange(1, 4))
    info = cell.info()
    assert info["failure_reason"] == "unstable_physics" and info["unstable_detail"]
    cell.close()


def test_pneumatic_jaw_closes_in_about_0p1_to_0p2_s(cell):
    from diffusion_policy.env.sim.dual_jaw_gripper import FINGER_STROKE_M
    cell.reset(seed=0)
    m, d = cell.model, cell.data
    for act, jaw in zip(cell._jaw_act, ("left", "right")):
        slide = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"gripper0_right_{jaw}_outer_slide")
        adr = m.jnt_qposadr[slide]
        d.ctrl[act] = 1.0  # valve to "close", in free air
        t = 0.0
        while d.qpos[adr] < 0.9 * FINGER_STROKE_M and t < 1.0:
            mujoco.mj_step(m, d)
            t += m.opt.timestep
        assert 0.08 < t < 0.25, f"{jaw} jaw took {t:.3f} s to close"


def test_importing_the_cell_hides_robosuites_import_noise_but_not_its_warnings():
    """robosuite's five import-time lines (private macro file, robosuite_models, mink IK) are not
    printed by our entry points; a warning robosuite logs later still reaches the user."""
    import subprocess
    import sys

    code = ("import diffusion_policy.env.sim\n"
            "from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER as log\n"
            "log.warning('controller saturated')\n")
    env = {k: v for k, v in os.environ.items() if k != "CHICGRASP_ROBOSUITE_IMPORT_WARNINGS"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert quiet.returncode == 0, quiet.stderr
    out = quiet.stdout + quiet.stderr
    assert "controller saturated" in out
    for noise in ("robosuite_models", "private macro file", "mink-based"):
        assert noise not in out, out
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**env, "CHICGRASP_ROBOSUITE_IMPORT_WARNINGS": "1"})
    assert "robosuite_models" in loud.stdout + loud.stderr


class _GoalLog:
    """Records the OSC's position goal at every controller update of a cell's robosuite env."""

    def __init__(self, env):
        self.goals, self._env = [], env
        self._orig = env._pre_action

        def pre_action(action, policy_step=False):
            self._orig(action, policy_step)
            self.goals.append(np.array(env.robots[0].part_controllers["right"].goal_pos))

        env._pre_action = pre_action


@pytest.mark.parametrize("mode", ["step", "linear"])
def test_linear_target_interpolation_ramps_the_goal_over_the_control_step(mode):
    c = make_sim_cell({"exemplar": "chi_1", "cameras": [], "target_interpolation": mode})
    try:
        c.reset(seed=1)
        p = c.get_obs()["robot_eef_pos"][-1].astype(float)
        a = np.concatenate([p, [0, 0]])
        c.exec_actions(a[None], np.array([c.now() + c.control_dt_s]))
        log = _GoalLog(c._env)
        jump = a + np.array([0.0, 0.05, 0.0, 0, 0])
        c.exec_actions(jump[None], np.array([c.now() + c.control_dt_s]))
        g = np.array(log.goals)[::c.cfg.controller_decimation]  # the OSC's updates
        lo, hi = g[:, 1].min(), g[:, 1].max()
        if mode == "step":  # the whole 5 cm at once (cell v2)
            assert hi - lo < 1e-9 and np.allclose(g[0], g[-1])
        else:  # from the previous target to the new one, evenly, arriving at the step's end
            steps = np.diff(g[:, 1])
            assert np.all(steps > 0) and np.allclose(steps, steps[0], rtol=1e-6)
            assert g[-1, 1] - g[0, 1] == pytest.approx(0.05 * (1 - 1 / len(g)), rel=1e-6)
            # and the next step starts from there: no jump back to the old target
            log.goals.clear()
            c.exec_actions(jump[None], np.array([c.now() + c.control_dt_s]))
            assert np.ptp(np.array(log.goals)[:, 1]) < 1e-9
    finally:
        c.close()
    with pytest.raises(ValueError, match="target_interpolation"):
        make_sim_cell({"exemplar": "chi_1", "cameras": [], "target_interpolation": "cubic"})
