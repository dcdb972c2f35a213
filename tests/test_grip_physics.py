"""Grip physics of the simulated cell: the jaw force comes from the pneumatic build, the pad-skin
contacts carry torsional friction, and the grip has a boundary (slippery skin, one leg) that physics,
not the script, decides. See docs/grip_physics.md."""
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from diffusion_policy.control.hybrid import HybridController
from diffusion_policy.control.scripted_expert import ScriptedExpert
from diffusion_policy.env.sim import make_sim_cell
from diffusion_policy.env.sim.carcass import SKIN_PRIORITY
from diffusion_policy.env.sim.cell import SimCellConfig
from diffusion_policy.env.sim.dual_jaw_gripper import PAD_CONDIM, PAD_PRIORITY
from diffusion_policy.env.sim.pneumatics import PneumaticJaw
from diffusion_policy.env.sim.presets import merge_cell, preset_settings
from diffusion_policy.env.sim_protocol import first_seed

DEV = first_seed("dev")
LIFT_REASONS = {"slip_during_lift", "dropped_in_transfer", "grasp_too_low"}


@pytest.fixture(scope="module")
def cell():
    c = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    yield c
    c.close()


def test_force_per_finger_matches_hand_figures():
    # HFZ16 at 0.45 MPa: pi/4 * 16^2 = 201.06 mm^2 -> 90.48 N piston force; x 0.65 / 2 fingers = 29.41 N
    assert PneumaticJaw(16, 0.45).piston_force_n == pytest.approx(90.478, abs=1e-3)
    assert PneumaticJaw(16, 0.45).force_per_finger_n == pytest.approx(29.405, abs=1e-3)
    # HFZ20 at 0.5 MPa, an ideal mechanism: 314.16 mm^2 * 0.5 / 2 = 78.54 N per finger
    assert PneumaticJaw(20, 0.5, efficiency=1.0).force_per_finger_n == pytest.approx(78.540, abs=1e-3)
    # force goes with bore^2 and with pressure
    assert PneumaticJaw(32, 0.45).force_per_finger_n / PneumaticJaw(16, 0.45).force_per_finger_n == pytest.approx(4.0)
    assert PneumaticJaw(16, 0.6).force_per_finger_n / PneumaticJaw(16, 0.3).force_per_finger_n == pytest.approx(2.0)


def test_bad_pneumatic_config_fails_with_the_key():
    with pytest.raises(ValueError, match="supply_pressure_mpa"):
        SimCellConfig.from_dict({"supply_pressure_mpa": 1.5})
    with pytest.raises(ValueError, match="cylinder_bore_mm"):
        SimCellConfig.from_dict({"cylinder_bore_mm": 0.5})


def test_cell_clamp_force_is_the_pneumatic_calculation(cell):
    cfg = SimCellConfig()
    expected = PneumaticJaw(cfg.cylinder_bore_mm, cfg.supply_pressure_mpa).force_per_finger_n
    assert cfg.clamp_force_n is None and cfg.jaw_clamp_force_n() == pytest.approx(expected)
    cell.reset(seed=DEV)
    assert cell.info()["clamp_force_n"] == pytest.approx(expected)
    for a in cell._jaw_act:
        assert cell.model.actuator_gear[a, 0] == pytest.approx(expected)
    # a regulator turned down lowers the force; an explicit clamp_force_n still wins
    assert SimCellConfig.from_dict({"supply_pressure_mpa": 0.3}).jaw_clamp_force_n() == pytest.approx(expected * 0.3 / cfg.supply_pressure_mpa)
    assert SimCellConfig.from_dict({"clamp_force_n": 12.0}).jaw_clamp_force_n() == 12.0


def test_pad_skin_contacts_have_torsional_friction(cell):
    m = cell.model
    assert PAD_CONDIM in (4, 6)
    for g in cell._pad_geoms:
        assert m.geom_condim[g] == PAD_CONDIM
        assert m.geom_priority[g] == PAD_PRIORITY > SKIN_PRIORITY  # the pad's condim/friction decide
        assert 0.0 < m.geom_friction[g, 1] < 0.01  # torsional coefficient (m): a skin patch a few mm across
    # the contacts MuJoCo actually makes between a clamped leg and the pads carry that condim
    cell.reset(seed=DEV)
    obs = cell.get_obs()
    agent = ScriptedExpert("expert", seed=DEV)
    pads = set(cell._pad_geoms)
    for _ in range(120):
        cell.exec_actions(agent.act(obs), [cell.now() + cell.control_dt_s])
        obs = cell.get_obs()
        d = cell.data
        pad_skin = [d.contact[i] for i in range(d.ncon)
                    if (d.contact[i].geom1 in pads) != (d.contact[i].geom2 in pads)
                    and ({d.contact[i].geom1, d.contact[i].geom2} & cell._carcass_geoms)]
        if pad_skin and agent.phase == "hold":
            assert all(c.dim == PAD_CONDIM for c in pad_skin)
            return
    pytest.fail("the expert never clamped a leg in 12 s")


def test_slippery_skin_makes_the_lift_fail(cell):
    r = HybridController(cell).run_episode(ScriptedExpert("expert", seed=DEV + 1), seed=DEV + 1,
                                           reset_options={"carcass": {"pad_friction": 0.05}})
    assert not r.success and r.failure_reason in LIFT_REASONS, r.failure_reason


def test_one_leg_grasp_does_not_hold_the_bird(cell):
    r = HybridController(cell).run_episode(ScriptedExpert("one_leg", seed=DEV + 2), seed=DEV + 2)
    assert not r.success and r.failure_reason == "one_leg_only", r.failure_reason


def test_default_grasp_offset_leaves_the_expert_unchanged():
    a, b = ScriptedExpert("expert", seed=7), ScriptedExpert("expert", seed=7, grasp_offset_m=(0, 0, 0))
    obs = {"robot_eef_pos": np.array([[0.5, 0.0, 0.3]]), "oracle_left_leg_pos": np.array([[0.7, 0.07, 0.014]]),
           "oracle_right_leg_pos": np.array([[0.7, -0.07, 0.014]]), "oracle_carcass_quat": np.array([[1.0, 0, 0, 0]])}
    for _ in range(40):
        np.testing.assert_array_equal(a.act(obs), b.act(obs))
    c = ScriptedExpert("expert", seed=7, grasp_offset_m=(0.02, 0.0, 0.0))
    for _ in range(200):
        out = c.act(obs)
    # the shifted grasp target lies 20 mm up the leg (towards the body, carcass +x = base +x here)
    assert out[0, 0] == pytest.approx(0.72, abs=0.006) and not math.isnan(out[0, 2])


def test_a_hock_clamped_above_its_centre_leaves_the_pads_at_speed_the_lower_hock_rule_holds_it():
    """The fast opt-in rehang (timed, x0.7) with the flowing expert, on a bird whose hocks lie
    ~7 mm apart in height (chi_1, dev seed 100013): centred on the higher hock, the pads close
    ~9 mm above the lower hock's centre, and the hanging bird's weight pulls that hock out of
    them in the transfer; centred on the lower hock (``grasp_height="lower_hock"``), neither hock
    is clamped more than the operator's few mm above its centre, and the bird hangs. On cell v2's
    settings (``--preset v2``: 0.4 MPa, whose weaker clamp lets such a hock walk out) under the
    rehang above; cell v3's 0.6 MPa holds it (docs/grip_physics.md)."""
    v2_cell, _ = preset_settings("v2")
    fast = make_sim_cell(merge_cell(v2_cell, {
        "exemplar": "chi_1", "cameras": [], "max_step_m": 0.12, "target_interpolation": "linear",
        "rehang": {"profile": "timed", "swing_period_s": 0.9, "speed_scale": 0.7, "hook_dwell_s": 0.1}}))
    try:
        seed, out = DEV + 13, {}
        for rule in ("higher_hock", "lower_hock"):
            agent = ScriptedExpert("expert", seed=seed, speed_scale=3.0, pace="flowing",
                                   grasp_height=rule, touchdown_speed_mps=None, pad_clearance_m=None)
            r = HybridController(fast).run_episode(agent, seed=seed)
            out[rule] = (r, fast.info()["pads_above_hock_m"])
    finally:
        fast.close()
    (high, high_pads), (low, low_pads) = out["higher_hock"], out["lower_hock"]
    assert not high.success and high.failure_reason == "dropped_in_transfer", high.failure_reason
    assert max(high_pads.values()) > 0.006 and min(high_pads.values()) < 0.004, high_pads
    assert low.success, low.failure_reason
    assert max(low_pads.values()) < 0.004 and min(low_pads.values()) < -0.003, low_pads
