"""The simulated cell's judge: one pure function from per-step features to (success, reason).

Table-driven tests on hand-written feature sequences (one per reason, plus the boundaries of
every threshold in ScoreConfig), then physics tests: each reason reached in the real cell by a
scripted style or a driven arm.
"""
from __future__ import annotations

import numpy as np
import pytest

from diffusion_policy.env.base import FAILURE_REASONS, final_reason
from diffusion_policy.env.sim.judge import SIM_REASONS, ScoreConfig, StepFeatures, judge

CFG = ScoreConfig()
BOTH = {"left": "left", "right": "right"}


def phase(n, t0, **kw):
    """n steps of the same features (10 Hz), starting at t0."""
    kw.setdefault("commanded", (True, True) if kw.get("clamped") else (False, False))
    return [StepFeatures(t=t0 + 0.1 * k, **kw) for k in range(n)]


def episode(*, clamp=BOTH, lift=0.12, slip=0.0, offset=0.0, lost=False, hang=True, released=True,
            collision_at=None, unstable_at=None, one_leg_at_liftoff=False):
    """A whole pick-and-rehang: approach, clamp, lift to `lift`, carry, release at the shackle."""
    legs = list(clamp)
    steps = phase(10, 0.0)  # approach: nothing held
    rel = lambda leg, d: np.array([0.0, 0.0, -d])  # noqa: E731  hock sliding down in its jaw
    steps += phase(5, 1.0, clamped=dict(clamp), hock_in_jaw={leg: rel(leg, 0.0) for leg in legs},
                   grasp_offset_m={leg: offset for leg in legs}, lift_m={"left": 0.0, "right": 0.0},
                   hock_to_jaw_m={leg: 0.0 for leg in ("left", "right")})
    if one_leg_at_liftoff:  # the second jaw closes only once the bird is already in the air
        steps += phase(3, 1.5, clamped={legs[0]: legs[0]}, commanded=(True, True),
                       lift_m={"left": 0.02, "right": 0.02}, hock_in_jaw={legs[0]: rel(legs[0], 0.0)})
    for k in range(10):  # lift
        h = lift * (k + 1) / 10
        steps.append(StepFeatures(t=2.0 + 0.1 * k, commanded=(True, True), clamped=dict(clamp),
                                  lift_m={"left": h, "right": h}, tilt_deg=1.0,
                                  hock_in_jaw={leg: rel(leg, slip * min(1.0, (k + 1) / 4)) for leg in legs},
                                  grasp_offset_m={leg: offset for leg in legs},
                                  hock_to_jaw_m={"left": 0.0, "right": 0.0}))
    up = lift if lift < CFG.lift_success_m else 0.6  # the legs stayed behind, or went up with the arm
    carry = phase(20, 3.0, clamped=dict(clamp), commanded=(True, True), lift_m={"left": up, "right": up},
                  hock_to_jaw_m={"left": 0.0, "right": 0.0}, tilt_deg=2.0)
    if lost:
        carry[10].hock_to_jaw_m = {"left": 0.2, "right": 0.0}
    steps += carry
    if released:
        steps += phase(10, 5.0, commanded=(False, False), lift_m={"left": up, "right": up}, hang_ok=hang)
    if collision_at is not None:
        steps[collision_at].collision = "robot0_link4_housing hit shackle_bar (80 N)"
    if unstable_at is not None:
        steps[unstable_at].unstable = "joint speed 900 (explosion)"
        del steps[unstable_at + 1:]
    return steps


TABLE = [
    ("success", episode(), None),
    ("missed_leg", episode(clamp={}), "missed_leg"),
    ("one_leg_only", episode(clamp={"right": "right"}), "one_leg_only"),
    ("one_leg_at_liftoff", episode(one_leg_at_liftoff=True), "one_leg_only"),
    ("never_lifted", episode(lift=0.03), "slip_during_lift"),
    ("slipped_on_the_way_up", episode(slip=CFG.slip_tolerance_m + 0.002), "slip_during_lift"),
    ("slip_within_tolerance", episode(slip=CFG.slip_tolerance_m - 0.002), None),
    ("too_low_and_lost", episode(offset=CFG.grasp_too_low_m + 0.005, lost=True), "grasp_too_low"),
    ("too_low_not_hung", episode(offset=CFG.grasp_too_low_m + 0.005, hang=False), "grasp_too_low"),
    ("too_low_but_hung", episode(offset=CFG.grasp_too_low_m + 0.005), None),
    ("dropped", episode(lost=True), "dropped_in_transfer"),
    ("not_released", episode(released=False), "not_hung"),
    ("released_not_hung", episode(hang=False), "not_hung"),
    ("collision", episode(collision_at=12), "collision"),
    ("collision_beats_success", episode(collision_at=50), "collision"),
    ("unstable", episode(unstable_at=30), "unstable_physics"),
    ("unstable_beats_collision", episode(collision_at=5, unstable_at=30), "unstable_physics"),
]


@pytest.mark.parametrize("name,steps,reason", TABLE, ids=[t[0] for t in TABLE])
def test_judge_table(name, steps, reason):
    v = judge(steps, CFG)
    assert v.reason == reason, (name, v.summary)
    assert v.success == (reason is None)
    assert v.reason is None or v.reason in FAILURE_REASONS
    if reason is None:
        assert v.summary["max_legs_clamped"] == 2 and v.summary["hung"] and v.summary["lift_time_s"] is not None


def test_judge_is_pure_and_every_reason_is_known_and_reachable():
    steps = episode(lost=True)
    assert judge(steps, CFG) == judge(steps, CFG)  # same input, same verdict
    assert set(SIM_REASONS) <= set(FAILURE_REASONS)
    reached = {r for _, _, r in TABLE if r} | {final_reason(None, stable_grasp=False)}
    assert reached == set(SIM_REASONS)  # the table covers every reason the simulated cell can give


def test_thresholds_come_from_score_config():
    steps = episode(slip=0.012)
    assert judge(steps, ScoreConfig()).success
    assert judge(steps, ScoreConfig(slip_tolerance_m=0.01)).reason == "slip_during_lift"
    assert judge(episode(lift=0.04), ScoreConfig(lift_success_m=0.03)).success
    too_low = episode(offset=0.03, hang=False)
    assert judge(too_low, ScoreConfig()).reason == "grasp_too_low"
    assert judge(too_low, ScoreConfig(grasp_too_low_m=0.04)).reason == "not_hung"
    with pytest.raises(ValueError, match="score.slip_tolerance_m"):
        ScoreConfig.from_dict({"slip_tolerance_m": -1})
    with pytest.raises(ValueError, match="unknown"):
        ScoreConfig.from_dict({"slip_tolerance": 0.01})


def test_the_summary_says_how_far_above_each_hock_the_pads_closed():
    """``pads_above_hock_m``: each hock's height below its jaw's centre (tool z points down) when
    both jaws first held it, i.e. how far above the hock's centre the pads closed."""
    steps = episode()
    first = next(i for i, s in enumerate(steps) if len(s.clamped) == 2)
    steps[first].hock_in_jaw = {"left": np.array([0.001, 0.0, 0.009]),
                                "right": np.array([0.0, 0.0, -0.002])}
    s = judge(steps, CFG).summary
    assert s["pads_above_hock_m"] == pytest.approx({"left": 0.009, "right": -0.002})
    assert judge(episode(clamp={"left": "left"}), CFG).summary["pads_above_hock_m"] == {}


def test_timeout_rule():
    assert final_reason(None, stable_grasp=False) == "timeout"
    assert final_reason("missed_leg", stable_grasp=False) == "timeout"
    assert final_reason("collision", stable_grasp=False) == "collision"
    assert final_reason("unstable_physics", stable_grasp=False) == "unstable_physics"
    assert final_reason("not_hung", stable_grasp=True) == "not_hung"


# ------------------------------------------------------------------ physics: reasons in the cell
@pytest.fixture(scope="module")
def cell():
    from diffusion_policy.env.sim import make_sim_cell

    c = make_sim_cell({"exemplar": "chi_2", "cameras": []})
    yield c
    c.close()


def _run(cell, style, seed, **kw):
    from diffusion_policy.control.hybrid import HybridController
    from diffusion_policy.control.scripted_expert import ScriptedExpert

    return HybridController(cell).run_episode(ScriptedExpert(style, seed=seed, **kw), seed=seed)


def test_physics_expert_succeeds_with_a_clean_collision_record(cell):
    r = _run(cell, "expert", 100_003)
    assert r.success, (r.failure_reason, r.info.get("collision"))
    assert r.info["collision"] is None and r.info["max_legs_clamped"] == 2


@pytest.mark.parametrize("style,reason", [("one_leg", "one_leg_only"), ("too_low", "grasp_too_low"),
                                          ("collide", "collision"), ("naive", "dropped_in_transfer"),
                                          ("early_close", "missed_leg")])
def test_physics_failure_styles_give_their_reason(cell, style, reason):
    results = []
    for k in range(2):  # the second seed only where the first bird failed another way
        results.append(_run(cell, style, 100_010 + k))
        if results[-1].failure_reason == reason:
            break
    assert reason in [r.failure_reason for r in results], [(r.failure_reason, r.info["collision"]) for r in results]
    if style == "collide":  # pressing on the breast: what hit what, and when
        r = next(r for r in results if r.failure_reason == "collision")
        assert "carcass_torso" in r.info["collision"] and r.info["collision_time_s"] is not None


def test_physics_arm_links_collide_with_the_cell(cell):
    import mujoco

    m = cell.model
    arm = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in cell._arm_geoms]
    assert any(n.startswith("robot0_link4") for n in arm) and any(n.startswith("robot0_link6") for n in arm)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    g = next(iter(cell._arm_geoms))
    collides = lambda a, b: bool(m.geom_contype[a] & m.geom_conaffinity[b] or m.geom_contype[b] & m.geom_conaffinity[a])  # noqa: E731
    assert collides(g, table)
    assert not collides(g, next(iter(cell._gripper_geoms)))  # arm and gripper never touch
    assert not any(collides(a, b) for a in cell._arm_geoms for b in cell._arm_geoms)
