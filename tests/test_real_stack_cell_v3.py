"""Cell v3's defaults on the real stack (the sim cell in real time behind the 250 Hz controller and
the fake jaw board), in a module of its own: a second real cell alive beside test_real_stack's
module fixture would starve that one's jaw link on a 2-core machine."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.realtime

SIM_CELL = dict(robot="sim", cameras=[{"key": "eye_in_hand_rgb"}], obs_hw=[64, 64],
                sim_hardware=dict(unlock_delay_s=0.3, jaw_watchdog_ms=300, cell={}))  # v3's defaults


def test_cell_v3s_expert_hangs_a_bird_through_the_real_stack_at_the_default_envelope():
    """Cell v3's defaults (the 4x expert, the timed 1 m/s rehang) on the real stack with the
    controller's default envelope (0.3 m/s): the pick trails the expert's targets and the rehang
    is planned at 30 % of its speeds (``rehang_within_path_cap``), not stretched in time; the bird
    hangs. (Stretched, the same episode ended ``not_hung``.)"""
    from diffusion_policy.control.hybrid import HybridConfig, HybridController
    from diffusion_policy.control.scripted_expert import ScriptedExpert
    from diffusion_policy.env.real.real_cell import RealCell
    from diffusion_policy.env.real.sim_hardware import WithGroundTruth

    cell = RealCell(SIM_CELL).start()
    try:
        assert cell.rehang_config.profile == "timed"
        assert cell.rehang_config.speed_scale == pytest.approx(0.3)
        seed = 1000000
        ctrl = HybridController(cell, HybridConfig(max_pick_time_s=15.0, timing="timed"))
        res = ctrl.run_episode(WithGroundTruth(ScriptedExpert(seed=seed, control_dt_s=cell.control_dt_s),
                                               cell.sim), seed=seed, reset_options={"exemplar": "chi_1"})
    finally:
        cell.close()
    sim_info = res.info["sim_info"]
    assert res.stable_grasp and sim_info["success"], sim_info["failure_reason"]
    assert not res.info["faults"]
