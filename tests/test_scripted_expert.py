"""The scripted expert, which defines the demonstrations: its operator draw and its procedure,
phase by phase, on the kinematic fake cell (no physics: the phases and jaw order are the point)."""
from __future__ import annotations

import numpy as np
import pytest

from diffusion_policy.control.hybrid import HybridController
from diffusion_policy.control.scripted_expert import (OPERATOR_RANGES, ScriptedExpert,
                                                      draw_operator)
from kinematic_fake_cell import KinematicFakeCell


def test_the_operator_draw_is_the_seeds_and_speed_scale_only_scales_the_speeds():
    a = draw_operator(np.random.default_rng([7, 0]), speed_scale=1.0)
    b = draw_operator(np.random.default_rng([7, 0]), speed_scale=2.0)
    assert b.speed_mps == pytest.approx(2 * a.speed_mps)
    assert b.descend_speed_mps == pytest.approx(2 * a.descend_speed_mps)
    for name in OPERATOR_RANGES:
        if name not in ("speed_mps", "descend_speed_mps"):
            assert getattr(a, name) == getattr(b, name)
        lo, hi = OPERATOR_RANGES[name]
        assert lo <= getattr(a, name) <= hi
    with pytest.raises(ValueError, match="speed_scale"):
        ScriptedExpert(speed_scale=0.0)


class PhaseLog(ScriptedExpert):
    def reset(self):
        super().reset()
        self.phases = []

    def act(self, obs):
        out = super().act(obs)
        if not self.phases or self.phases[-1] != self.phase:
            self.phases.append(self.phase)
        return out


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_the_expert_goes_through_its_phases_in_order_right_jaw_first(scale):
    cell = KinematicFakeCell(cameras=())
    agent = PhaseLog("expert", seed=3, control_dt_s=cell.control_dt_s, speed_scale=scale)
    jaws = []
    r = HybridController(cell, max_pick_time_s=30.0).run_episode(
        agent, seed=3, on_step=lambda obs, a: jaws.append(tuple(a[3:5])))
    assert agent.phases == ["approach", "descend", "close_first", "shift", "close_second", "hold"]
    first_closed = next(j for j in jaws if any(j))
    assert first_closed == (0.0, 1.0)  # the right jaw first, as the paper's operators did
    assert r.stable_grasp
    if scale == 2.0:
        slow = PhaseLog("expert", seed=3, control_dt_s=cell.control_dt_s, speed_scale=1.0)
        r1 = HybridController(KinematicFakeCell(cameras=()), max_pick_time_s=30.0).run_episode(
            slow, seed=3)
        assert r.pick_time_s < 0.8 * r1.pick_time_s  # twice the speed: a clearly faster pick


def test_the_flowing_pace_joins_the_phases_without_waits_and_fires_only_aligned():
    """Same seed, same operator: the flowing pace reacts while the arm settles and closes the
    second jaw as the shift arrives, so the pick is shorter; the right jaw still closes first,
    each valve only with the TCP within the alignment tolerance of its spot."""
    from diffusion_policy.control.scripted_expert import PACES

    times = {}
    for pace in PACES:
        cell = KinematicFakeCell(cameras=())
        agent = PhaseLog("expert", seed=5, control_dt_s=cell.control_dt_s, pace=pace)
        fired = []

        def on_step(obs, a, agent=agent, fired=fired):
            eef = np.asarray(obs["robot_eef_pos"], dtype=np.float64).reshape(-1, 3)[-1]
            fired.append((tuple(a[3:5]), agent.phase, eef))

        r = HybridController(cell, max_pick_time_s=30.0).run_episode(agent, seed=5, on_step=on_step)
        assert r.stable_grasp
        assert agent.phases == ["approach", "descend", "close_first", "shift", "close_second", "hold"]
        first = next(i for i, (j, _, _) in enumerate(fired) if any(j))
        assert fired[first][0] == (0.0, 1.0)
        times[pace] = r.pick_time_s
    assert times["flowing"] < times["operator"] - 0.25  # at least the saved reactions
    with pytest.raises(ValueError, match="pace"):
        ScriptedExpert(pace="hurried")


def test_a_flowing_valve_waits_for_the_arm_to_arrive():
    """If the reaction is over before the TCP is over the leg, the valve waits for it."""
    agent = ScriptedExpert("expert", seed=1, pace="flowing")
    agent.p.reaction_steps = 0
    first = np.array([0.7, 0.0, 0.02])
    legs_z = first[2] - agent.p.grasp_dz_m  # the grasp height is the hocks' plus grasp_dz_m
    obs = {"robot_eef_pos": first + np.array([0.0, 0.0, 0.03]),
           "oracle_right_leg_pos": np.array([first[0], first[1] - 0.07, legs_z]),
           "oracle_left_leg_pos": np.array([first[0], first[1] + 0.07, legs_z])}
    agent.act(obs)  # first view
    agent.phase, agent.wait = "close_first", 0
    agent.act(obs)  # 3 cm above the spot: not aligned
    assert agent.jaws.tolist() == [0.0, 0.0] and agent.phase == "close_first"
    obs["robot_eef_pos"] = first.copy()
    agent.act(obs)
    assert agent.jaws.tolist() == [0.0, 1.0] and agent.phase == "shift"


def test_the_grasp_height_rule_picks_which_hock_the_pads_centre_on():
    """Both jaws close at the TCP's height. ``higher_hock`` (cell v2's demos) centres the pads on
    the higher hock, ``lower_hock`` on the lower one; the operator draw is the same either way."""
    from diffusion_policy.control.scripted_expert import GRASP_HEIGHTS

    obs = {"robot_eef_pos": np.array([0.7, 0.0, 0.15]),
           "oracle_right_leg_pos": np.array([0.70, -0.07, 0.021]),  # 8 mm above the left one
           "oracle_left_leg_pos": np.array([0.70, 0.07, 0.013])}
    spots = {}
    for rule in GRASP_HEIGHTS:
        agent = ScriptedExpert("expert", seed=2, grasp_height=rule, pad_clearance_m=None)
        agent.phase = "descend"
        for _ in range(200):  # the target reaches the first jaw's spot (the TCP stays put)
            agent.act(obs)
        spots[rule] = (agent.target[2], agent.p)
    dz = spots["higher_hock"][1].grasp_dz_m
    assert spots["higher_hock"][0] == pytest.approx(0.021 + dz, abs=2e-3)
    assert spots["lower_hock"][0] == pytest.approx(0.013 + dz, abs=2e-3)
    a, b = spots["higher_hock"][1], spots["lower_hock"][1]
    assert {k: v for k, v in vars(a).items() if k != "grasp_height"} == {
        k: v for k, v in vars(b).items() if k != "grasp_height"}
    with pytest.raises(ValueError, match="grasp_height"):
        ScriptedExpert(grasp_height="middle")


def _descent_targets(agent, obs, steps=200):
    agent.act(obs)  # first view
    agent.phase = "descend"
    agent.p.pause_prob, agent.p.jitter_m = 0.0, 0.0  # the descent alone, no hesitation
    zs = [agent.target[2]]
    for _ in range(steps):
        agent.act(obs)
        zs.append(agent.target[2])
        if agent.phase != "descend":
            break
    return np.array(zs)


def test_the_touchdown_caps_only_the_last_part_of_a_fast_descent():
    """``touchdown_speed_mps`` slows the descent's last ``touchdown_m`` (the pads meet the table
    gently at any --expert-speed); above it, and without a cap, the descent keeps its speed."""
    obs = {"robot_eef_pos": np.array([0.7, -0.07, 0.12]),
           "oracle_right_leg_pos": np.array([0.70, -0.14, 0.013]),
           "oracle_left_leg_pos": np.array([0.70, 0.0, 0.013])}
    dt = 0.1
    # the descent alone (cell v2's pace: the phase ends where the target arrives), no floor under it
    free = dict(speed_scale=4.0, pace="operator", grasp_height="higher_hock", pad_clearance_m=None)
    fast = _descent_targets(ScriptedExpert("expert", seed=4, touchdown_speed_mps=None, **free), dict(obs))
    cap = 0.05  # m/s: 5 mm a 10 Hz step, against the operator's ~28 mm at 4x
    capped_agent = ScriptedExpert("expert", seed=4, touchdown_speed_mps=cap, **free)
    capped = _descent_targets(capped_agent, dict(obs))
    grasp_z = capped[-1]
    band = capped_agent.p.touchdown_m
    steps = -np.diff(capped)
    in_band = capped[:-1] - grasp_z <= band + 1e-9  # the step starts within the band
    assert in_band.any() and (~in_band).any()
    assert steps[in_band].max() <= cap * dt + 1e-9
    assert steps[~in_band].max() > 4 * cap * dt  # above the band: the operator's fast descent
    assert (-np.diff(fast)).max() > 4 * cap * dt  # no cap: fast all the way down
    def arrival(zs):  # the step at which the target reaches the grasp height
        return int(np.argmax(np.abs(zs - zs[-1]) < 1e-9))

    assert arrival(fast) < arrival(capped) <= arrival(fast) + 3  # the cap costs a few steps
    # a cap above the operator's speed changes nothing: v2's demos (1x, <= 0.09 m/s) are the same
    v2 = dict(speed_scale=1.0, pace="operator", grasp_height="higher_hock", pad_clearance_m=None)
    slow = _descent_targets(ScriptedExpert("expert", seed=4, touchdown_speed_mps=None, **v2), dict(obs))
    slow_capped = _descent_targets(ScriptedExpert("expert", seed=4, touchdown_speed_mps=0.1, **v2),
                                   dict(obs))
    assert np.array_equal(slow, slow_capped)
    with pytest.raises(ValueError, match="touchdown_speed_mps"):
        ScriptedExpert(touchdown_speed_mps=0.0)


def test_the_pad_clearance_keeps_the_pads_off_the_table_and_only_raises_low_grasps():
    """With ``pad_clearance_m`` the TCP never aims below the pads' half height plus the clearance
    (the pads' lower edges stay that far above the table, z = 0); a grasp already above it, and
    every grasp without the option, is where the grasp-height rule puts it."""
    from diffusion_policy.control.scripted_expert import PAD_HALF_HEIGHT_M
    from diffusion_policy.env.sim.dual_jaw_gripper import PAD_HALF_HEIGHT_M as GRIPPER_PADS

    assert PAD_HALF_HEIGHT_M == GRIPPER_PADS  # the expert's copy of the gripper's geometry

    def spot(hock_z, clearance):
        obs = {"robot_eef_pos": np.array([0.7, 0.0, 0.15]),
               "oracle_right_leg_pos": np.array([0.70, -0.07, hock_z]),
               "oracle_left_leg_pos": np.array([0.70, 0.07, hock_z + 0.004])}
        agent = ScriptedExpert("expert", seed=2, grasp_height="lower_hock", pad_clearance_m=clearance)
        agent.phase = "descend"
        for _ in range(200):
            agent.act(obs)
        return agent.target[2], agent.p.grasp_dz_m

    z, dz = spot(0.010, None)
    assert z == pytest.approx(0.010 + dz, abs=2e-3)  # pads 6 mm into the table's plane
    z, _ = spot(0.010, 0.002)
    assert z == pytest.approx(PAD_HALF_HEIGHT_M + 0.002, abs=2e-3)
    z, dz = spot(0.022, 0.002)
    assert z == pytest.approx(0.022 + dz, abs=2e-3)  # a high hock: unchanged
    with pytest.raises(ValueError, match="pad_clearance_m"):
        ScriptedExpert(pad_clearance_m=-0.001)


def test_the_brisk_pace_descends_as_the_approach_target_arrives():
    """``brisk``: the descent starts the step the approach's target reaches the spot above the
    legs, with the arm still on its way; ``flowing`` waits for the arm to be within 1 cm."""
    above_z = None
    phases = {}
    for pace in ("flowing", "brisk"):
        agent = ScriptedExpert("expert", seed=1, pace=pace)
        agent.p.pause_prob = 0.0
        first = np.array([0.7, 0.0, 0.02])
        legs_z = first[2] - agent.p.grasp_dz_m
        obs = {"robot_eef_pos": np.array([0.7, 0.07, 0.3]),
               "oracle_right_leg_pos": np.array([first[0], first[1] - 0.07, legs_z]),
               "oracle_left_leg_pos": np.array([first[0], first[1] + 0.07, legs_z])}
        agent.act(obs)  # first view: the approach starts from here
        above_z = agent.p.approach_z_m
        agent.progress = 1.0  # its target has arrived above the spot ...
        agent.target = np.array([0.7, 0.0, above_z])
        obs["robot_eef_pos"] = np.array([0.7, 0.07, above_z + 0.03])  # ... the arm 3 cm short
        agent.act(obs)
        phases[pace] = agent.phase
    assert phases == {"flowing": "approach", "brisk": "descend"}
    assert above_z is not None
