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
    a = draw_operator(np.random.default_rng([7, 0]))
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
        slow = PhaseLog("expert", seed=3, control_dt_s=cell.control_dt_s)
        r1 = HybridController(KinematicFakeCell(cameras=()), max_pick_time_s=30.0).run_episode(
            slow, seed=3)
        assert r.pick_time_s < 0.8 * r1.pick_time_s  # twice the speed: a clearly faster pick
