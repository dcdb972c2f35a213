"""The timed rehang: blended corners, time-optimal timing under the UR10e's limits checked in joint
space, swing shaping, and the 7 waypoints' jaw sequence kept."""
import itertools

import numpy as np
import pytest

from diffusion_policy.action import RehangConfig, RehangTrajectory
from diffusion_policy.control import trajectory as T
from diffusion_policy.control.ur10e_kinematics import (TOOL_DOWN_R, forward_kinematics,
                                                       forward_kinematics_batch, solve_ik)

SIM_REHANG = dict(shackle_pos_m=(0.35, -0.45, 0.75), transfer_z_m=0.755, entry="side",
                  approach_offset_m=(0.12, 0.0, 0.0), hook_clearance_m=0.005, lift_m=0.12,
                  withdraw_up_m=0.08, max_speed_mps=0.25, max_accel_mps2=0.3, release_dwell_s=1.5)


def test_batched_kinematics_match_the_reference_and_ik_solves_tool_down():
    rng = np.random.default_rng(0)
    q = rng.uniform(-2.5, 2.5, (8, 6))
    tool = np.eye(4)
    tool[2, 3] = 0.2
    assert np.allclose(forward_kinematics_batch(q, tool),
                       np.stack([forward_kinematics(x, tool) for x in q]), atol=1e-12)
    seed = T.Q_SEED
    target = np.array([0.7, 0.1, 0.3])
    for qq in (solve_ik(target, TOOL_DOWN_R, seed, tool),  # the sim's home-pose settings
               T.joint_path(target[None], T.MotionLimits())[0]):  # the rehang planner's
        T_ = forward_kinematics(qq, tool)
        assert np.allclose(T_[:3, 3], target, atol=1e-8) and np.allclose(T_[:3, :3], TOOL_DOWN_R,
                                                                         atol=1e-8)


def test_blends_stay_inside_the_corner_and_keep_the_ends():
    w = np.array([[0, 0, 0], [0, 0, 0.5], [0.5, 0, 0.5]], float)
    pts = T.blended_path(w, 0.1, 0.005)
    assert np.allclose(pts[0], w[0]) and np.allclose(pts[-1], w[-1])
    # inside the triangle of the corner: x >= 0, z <= 0.5, and only near the corner off the lines
    assert pts[:, 0].min() >= -1e-12 and pts[:, 2].max() <= 0.5 + 1e-12
    off = (pts[:, 0] > 1e-9) & (pts[:, 2] < 0.5 - 1e-9)
    assert off.any() and np.all(np.linalg.norm(pts[off] - w[1], axis=1) <= 0.1 * np.sqrt(2) + 1e-9)
    # no kink: consecutive directions turn by a few degrees at most
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((d[1:] * d[:-1]).sum(1), -1, 1))).max() < 15


def test_a_timed_move_is_rest_to_rest_within_the_tcp_and_joint_limits():
    lim = T.MotionLimits(tcp_speed_mps=0.8)
    w = np.array([[0.8, 0.0, 0.06], [0.8, 0.0, 0.6], [0.45, -0.45, 0.6]])
    move = T.plan_move(w, lim, [0.1])
    t = np.arange(0.0, move.duration_s, 0.005)
    p = move.at(t)
    assert np.allclose(p[0], w[0], atol=1e-6) and np.allclose(move.at([move.duration_s])[0], w[-1],
                                                              atol=1e-6)
    v = np.linalg.norm(np.gradient(p, t, axis=0), axis=1)
    assert v[0] < 0.02 and v[-1] < 0.02  # starts and ends at rest
    assert v.max() <= 0.8 + 1e-3
    chk = T.check_joint_limits(t, p, lim)
    assert chk.within, chk
    # and it is much faster than rest-to-rest segments at the v2 cell's 0.25 m/s
    assert move.duration_s < 0.5 * sum(np.linalg.norm(np.diff(w, axis=0), axis=1)) / 0.25


def residual_swing(g, d, period, axis=0):
    """The largest swing angle (arbitrary units) after time ``d`` of a linear pendulum of
    ``period`` hung from the path ``g`` and driven by its ``axis`` acceleration."""
    w_n = 2 * np.pi / period
    dt = 0.001
    t = np.arange(0.0, d + 3 * period, dt)
    x = g(t)[:, axis]
    acc = np.gradient(np.gradient(x, dt), dt)
    th, om, out = 0.0, 0.0, []
    for a in acc:  # th'' = -w^2 th - a / L (small angles; L folded into the units)
        om += (-w_n ** 2 * th - a) * dt
        th += om * dt
        out.append(th)
    out = np.array(out)
    return np.abs(out[t > d]).max(), np.abs(out).max()


def test_the_zero_vibration_shaper_leaves_a_pendulum_at_rest_and_never_adds_speed():
    """A linear pendulum (the hanging carcass) hung from the TCP: its swing after the move is
    nearly gone when the move is shaped for its period, not when it is not."""
    period = 0.9
    lim = T.MotionLimits()
    pts = T.blended_path(np.array([[0.8, 0.0, 0.6], [0.45, -0.45, 0.6]]), 0.0, 0.01)
    duration, f = T.time_optimal(pts, lim)
    plain, _ = residual_swing(f, duration, period)
    d2, g = T.shaped(f, duration, period)
    shaped_res, _ = residual_swing(g, d2, period)
    assert d2 == pytest.approx(duration + period / 2)
    assert shaped_res < 0.1 * plain
    t = np.arange(0.0, d2, 0.005)
    assert np.linalg.norm(np.gradient(g(t), t, axis=0), axis=1).max() <= lim.tcp_speed_mps + 1e-3


GRASPS = [np.array(g) for g in itertools.product((0.68, 0.86), (-0.1, 0.1), (0.03, 0.08))]


@pytest.mark.parametrize("grasp", GRASPS + [np.array([0.78, 0.0, 0.05])],
                         ids=lambda g: "_".join(f"{v:.2f}" for v in g))
def test_every_timed_rehang_over_the_pick_area_is_within_the_ur10e_limits(grasp):
    cfg = RehangConfig(**SIM_REHANG, profile="timed", swing_period_s=0.9)
    traj = RehangTrajectory(grasp, cfg)
    t = np.arange(0.0, traj.duration_s, 0.01)
    a = traj.at(t)
    chk = T.check_joint_limits(t, a[:, :3], T.MotionLimits())
    assert chk.within, (grasp, chk)
    names = dict(zip(traj.names, traj.waypoint_times_s))
    assert np.all(np.diff(traj.waypoint_times_s) >= 0)
    # jaws closed until the release, open from it; ends on the withdraw point
    assert np.all(a[t < names["hook"], 3:] == 1.0)
    assert np.all(traj.at([names["release"] + 1e-6])[0, 3:] == 0.0)
    assert np.allclose(traj.at([traj.duration_s])[0, :3], traj.waypoints[-1, :3], atol=1e-6)
    seg = RehangTrajectory(grasp, RehangConfig(**SIM_REHANG))
    t_seg = dict(zip(seg.names, seg.waypoint_times_s))
    assert names["hook"] < 0.6 * t_seg["hook"]  # to the shackle in well under the v2 time


@pytest.mark.parametrize("grasp", [np.array([0.56, -0.02, 0.016]), GRASPS[-1]],
                         ids=lambda g: "_".join(f"{v:.2f}" for v in g))
def test_the_fast_presets_rehang_is_within_the_limits_and_its_margin_buys_time(grasp):
    """config/sim_preset/fast.yaml's rehang (planned at 95 % of the limits, then checked at 100 %)
    stays within the UR10e's joint limits sampled every 10 ms, and never reaches the shackle later
    than the same rehang planned at the default 90 %: from where the birds' legs lie (x ~0.56 m)
    ~0.15 s sooner; far out (x 0.86 m), where a joint's acceleration binds and the move is
    re-planned, about as soon."""
    import dataclasses

    from diffusion_policy.env.sim.cell import SimCellConfig
    from diffusion_policy.env.sim.presets import load_preset

    cfg = SimCellConfig.from_dict(load_preset("fast")["cell"]).rehang_config()
    assert cfg.plan_margin == 0.95
    fast = RehangTrajectory(grasp, cfg)
    t = np.arange(0.0, fast.duration_s, 0.01)
    chk = T.check_joint_limits(t, fast.at(t)[:, :3], T.MotionLimits())
    assert chk.within, (grasp, chk)
    slow = RehangTrajectory(grasp, dataclasses.replace(cfg, plan_margin=0.9))
    hook = list(fast.names).index("hook")
    assert fast.waypoint_times_s[hook] <= slow.waypoint_times_s[hook] + 1e-3
    if grasp[0] < 0.6:
        assert fast.waypoint_times_s[hook] < slow.waypoint_times_s[hook] - 0.1


def test_bad_rehang_profile_and_speed_scale_are_refused():
    with pytest.raises(ValueError, match="rehang.profile"):
        RehangConfig(profile="fast")
    with pytest.raises(ValueError, match="speed_scale"):
        RehangConfig(profile="timed", speed_scale=1.5)
    with pytest.raises(ValueError, match="plan_margin"):
        RehangConfig(profile="timed", plan_margin=1.2)


def test_the_sim_cell_refuses_a_timed_rehang_its_step_cap_would_clip():
    from diffusion_policy.env.sim.cell import SimCellConfig

    with pytest.raises(ValueError, match="raise max_step_m"):  # cell v2's 0.05 m a step
        SimCellConfig.from_dict(dict(max_step_m=0.05, rehang=dict(profile="timed")))
    with pytest.raises(ValueError, match="unknown field"):
        SimCellConfig.from_dict(dict(rehang=dict(profil="timed")))
    cfg = SimCellConfig.from_dict(dict(max_step_m=0.05, rehang=dict(profile="timed", speed_scale=0.5)))
    assert cfg.rehang_config().profile == "timed"  # 0.05 m a step at 10 Hz: within the cap


def test_smoothing_limits_the_jerk_and_composes_with_the_swing_shaper():
    """A moving average over ``smooth_s`` turns the bang-bang acceleration of a time-optimal
    move into ramps (jerk <= a_max / smooth_s), adds ``smooth_s`` to the move and never adds
    speed or acceleration; it composes with the ZV shaper (impulses sum to one)."""
    d, a = T.shaper(0.9, 0.2)
    assert a.sum() == pytest.approx(1.0) and d.max() == pytest.approx(0.45 + 0.2)
    assert len(T.shaper(None, None)[0]) == 1
    lim = T.MotionLimits()
    pts = T.blended_path(np.array([[0.8, 0.0, 0.6], [0.45, -0.45, 0.6]]), 0.0, 0.01)
    duration, f = T.time_optimal(pts, lim)
    dt = 0.002

    def peaks(g, dur):
        t = np.arange(0.0, dur, dt)
        x = g(t)
        v = np.gradient(x, dt, axis=0)
        acc = np.gradient(v, dt, axis=0)
        jerk = np.gradient(acc, dt, axis=0)
        return np.abs(acc).max(), np.abs(jerk).max()

    a0, j0 = peaks(f, duration)
    d1, g = T.shaped(f, duration, None, 0.2)
    a1, j1 = peaks(g, d1)
    assert d1 == pytest.approx(duration + 0.2)
    assert a1 <= a0 + 1e-3
    # the discrete moving average (11 impulses) steps the acceleration by a_max / 11 each
    # 20 ms: jerk ~ a_max / 0.2 s, far below the unshaped move's steps
    assert j1 < 0.2 * j0
    with pytest.raises(ValueError, match="smooth_s"):
        RehangConfig(profile="timed", smooth_s=-0.1)


def test_shaping_only_the_horizontal_motion_stops_the_swing_and_lifts_the_bird_first():
    """``axes="xy"`` (a crane shapes its trolley, not its hoist): the height keeps the unshaped
    timing, x and y are the fully shaped ones, the swing still stops with the move, and at every
    distance sideways the TCP is at least as high as with all three axes shaped."""
    period = 0.9
    lim = T.MotionLimits()
    w = np.array([[0.56, 0.0, 0.02], [0.56, 0.0, 0.6], [0.47, -0.45, 0.755]])
    duration, f = T.time_optimal(T.blended_path(w, [0.3], 0.01), lim)
    d3, g3 = T.shaped(f, duration, period)
    dxy, gxy = T.shaped(f, duration, period, axes="xy")
    assert dxy == pytest.approx(d3)
    t = np.arange(0.0, dxy, 0.005)
    p3, pxy = g3(t), gxy(t)
    assert np.allclose(pxy[:, :2], p3[:, :2]) and np.allclose(pxy[:, 2], f(t)[:, 2])
    for axis in (0, 1):
        assert residual_swing(gxy, dxy, period, axis)[0] < 0.1 * residual_swing(f, duration, period,
                                                                                axis)[0]
    side = lambda p: np.linalg.norm(p[:, :2] - w[0, :2], axis=1)
    for r in (0.01, 0.03, 0.1, 0.3):  # lowest point at least r sideways
        assert pxy[side(pxy) >= r, 2].min() >= p3[side(p3) >= r, 2].min() - 1e-9
    assert pxy[side(pxy) >= 0.01, 2].min() > p3[side(p3) >= 0.01, 2].min() + 0.1  # clearly higher
    with pytest.raises(ValueError, match="axes"):
        T.shaped(f, duration, period, axes="z")


def test_plan_move_re_plans_a_shaped_path_that_is_faster_than_the_tcp_limit(monkeypatch):
    """Shaping x and y but not z lets the axes' speeds peak at different times, so the shaped
    path's TCP speed is no longer bounded by the plan's: the planner checks it. Here a shaper that
    plays the path 25 % faster (joint accelerations still well inside) must be caught and the move
    re-planned slower."""
    real = T.shaped

    def hurried(f, d, *a, **k):
        d2, g = real(f, d, *a, **k)
        return d2 / 1.25, lambda t: g(np.asarray(t, dtype=np.float64) * 1.25)

    lim = T.MotionLimits(tcp_speed_mps=0.5, tcp_accel_mps2=0.3)
    w = np.array([[0.8, 0.0, 0.6], [0.45, -0.45, 0.6]])
    honest = T.plan_move(w, lim, margin=1.0)
    monkeypatch.setattr(T, "shaped", hurried)
    move = T.plan_move(w, lim, margin=1.0)
    t = np.linspace(0.0, move.duration_s, 2000)
    v = np.linalg.norm(np.gradient(move.at(t), t, axis=0), axis=1)
    assert v.max() <= 0.5 * 1.01
    assert move.duration_s > honest.duration_s / 1.25 + 0.05  # re-planned: not the first plan hurried


def test_a_straight_move_leaves_briskly_and_brakes_at_its_own_limit():
    """``straight_move``: with the start's acceleration equal to the braking one it is the plain
    rest-to-rest trapezoid (``trapezoid_duration``); a brisker start is sooner and brakes no
    harder; it ends on its target, at rest, within the joint limits."""
    from diffusion_policy.action import trapezoid_duration

    a, b = np.array([0.47, -0.45, 0.755]), np.array([0.35, -0.45, 0.755])
    lim = T.MotionLimits(0.5, 0.8)
    same = T.straight_move(a, b, lim, 0.8, margin=1.0)
    assert same.duration_s == pytest.approx(trapezoid_duration(0.12, 0.5, 0.8), rel=1e-9)
    brisk = T.straight_move(a, b, lim, 1.6, margin=1.0)
    assert brisk.duration_s < same.duration_s - 0.08
    dt = 0.001
    t = np.arange(0.0, brisk.duration_s + dt / 2, dt)
    p = brisk.at(t)
    assert np.allclose(p[0], a) and np.allclose(p[-1], b, atol=1e-9)
    x = p[:, 0]
    v = np.gradient(x, dt)
    acc = np.gradient(v, dt)
    assert np.abs(v).max() <= 0.5 + 1e-6 and abs(v[-1]) < 0.01
    assert acc[5:len(t) // 3].min() == pytest.approx(-1.6, rel=0.02)  # leaves at 1.6 m/s^2 (-x)
    assert acc[-len(t) // 3:-5].max() == pytest.approx(0.8, rel=0.02)  # brakes at 0.8
    assert acc[:-5].max() <= 0.8 * 1.02
    assert T.check_joint_limits(t[::10], p[::10], T.MotionLimits()).within
    planned = T.straight_move(a, b, lim, 1.6)  # at the default 90 % margin: a little later
    assert planned.duration_s > brisk.duration_s
    with pytest.raises(ValueError, match="start_accel"):
        T.straight_move(a, b, lim, 0.0)


def test_the_bird_is_off_the_table_before_the_rehang_goes_sideways():
    """``clear_z_m``: straight up to that height, then one diagonal on to the shackle. With the
    fast preset's rehang, wherever the TCP is more than 2 cm sideways of the grasp it is above
    0.52 m, so the largest bird (0.47 m from the hocks to the body's end, heldout_1) hangs clear
    of the table; and it reaches the shackle sooner than rising to the transfer height first."""
    import dataclasses

    from diffusion_policy.env.sim.cell import SimCellConfig
    from diffusion_policy.env.sim.presets import load_preset

    cfg = SimCellConfig.from_dict(load_preset("fast")["cell"]).rehang_config()
    assert cfg.clear_z_m is not None and cfg.swing_axes == "xy"
    for grasp in (np.array([0.56, -0.02, 0.016]), np.array([0.66, 0.1, 0.02]),
                  np.array([0.5, -0.12, 0.02])):
        traj = RehangTrajectory(grasp, cfg)
        retreat = traj.waypoints[list(traj.names).index("retreat"), :3]
        assert np.allclose(retreat, [grasp[0], grasp[1], cfg.clear_z_m])
        hook = list(traj.names).index("hook")
        t = np.arange(0.0, traj.waypoint_times_s[hook], 0.005)
        p = traj.at(t)[:, :3]
        side = np.linalg.norm(p[:, :2] - grasp[:2], axis=1)
        assert p[side > 0.02, 2].min() > 0.52, grasp
        v = np.linalg.norm(np.gradient(p, t, axis=0), axis=1)
        assert v.max() <= cfg.tcp_speed_mps * 1.01
        upright = RehangTrajectory(grasp, dataclasses.replace(cfg, clear_z_m=None))
        assert np.allclose(upright.waypoints[1, :3], [grasp[0], grasp[1], cfg.transfer_z_m])
        assert traj.waypoint_times_s[hook] < upright.waypoint_times_s[hook] - 0.1


def test_bad_clear_height_swing_axes_and_slide_start_are_refused():
    with pytest.raises(ValueError, match="clear_z_m"):
        RehangConfig(profile="timed", clear_z_m=0.0)
    with pytest.raises(ValueError, match="swing_axes"):
        RehangConfig(profile="timed", swing_axes="z")
    with pytest.raises(ValueError, match="entry_start_accel_mps2"):
        RehangConfig(profile="timed", entry_start_accel_mps2=-1.0)



def test_the_batched_joint_path_is_the_point_by_point_one_and_refuses_what_is_out_of_reach():
    """``joint_path`` solves every 8th point in turn and the rest in one batch from the joint
    interpolation of their neighbours: the same joint angles as solving every point from the
    one before it (the branch kept), ~5x sooner; a point out of reach still raises."""
    from diffusion_policy.control.ur10e_kinematics import solve_ik_batch

    lim = T.MotionLimits()
    w = np.array([[0.558, -0.022, 0.018], [0.558, -0.022, 0.6], [0.47, -0.45, 0.755],
                  [0.35, -0.45, 0.755]])
    pts = T.blended_path(w, [0.0, 0.3], 0.01)
    batched, one_by_one = T.joint_path(pts, lim), T.joint_path(pts, lim, stride=1)
    assert np.abs(batched - one_by_one).max() < 1e-7
    tool = lim.tool()
    reached = forward_kinematics_batch(batched, tool)[:, :3, 3]
    assert np.abs(reached - pts).max() < 1e-8
    q, err = solve_ik_batch(pts[:5], TOOL_DOWN_R, one_by_one[:5] + 0.01, tool)
    assert err.max() < 1e-9 and np.abs(q - one_by_one[:5]).max() < 1e-7
    with pytest.raises(ValueError, match="out of the UR10e's reach"):
        T.joint_path(np.array([[0.6, 0.0, 0.3], [1.6, 0.0, 0.3]]), lim)


def test_the_real_cell_plans_a_timed_rehang_within_its_path_cap_instead_of_stretching_it():
    """Under a path cap below the rehang's 1 m/s (the real cell's default 0.3 m/s), the timed
    rehang is planned at that speed (``speed_scale`` lowered, the swing shaping re-planned at the
    new timing); a rehang within the cap, and the segments one, are left as they are."""
    import dataclasses

    from diffusion_policy.env.real.real_cell import rehang_within_path_cap
    from diffusion_policy.env.sim.cell import SimCellConfig

    cfg = SimCellConfig().rehang_config()  # cell v3's: timed, 1 m/s
    assert cfg.profile == "timed"
    same, k = rehang_within_path_cap(cfg, 1.0)
    assert same is cfg and k == 1.0
    seg = dataclasses.replace(cfg, profile="segments")
    assert rehang_within_path_cap(seg, 0.3) == (seg, 1.0)
    slow, k = rehang_within_path_cap(cfg, 0.3)
    assert k == pytest.approx(0.3) and slow.speed_scale == pytest.approx(0.3)
    grasp = (0.56, 0.0, 0.03)
    fast_traj, slow_traj = RehangTrajectory(grasp, cfg), RehangTrajectory(grasp, slow)
    t = np.arange(0.0, slow_traj.duration_s, 0.01)
    speed = np.linalg.norm(np.diff(slow_traj.at(t)[:, :3], axis=0), axis=1) / 0.01
    assert speed.max() <= 0.3 * 1.01, speed.max()
    assert speed.max() > 0.2  # planned up to the cap, not far under it
    assert slow_traj.duration_s > 1.5 * fast_traj.duration_s


def test_the_real_cell_reports_its_controllers_workspace_box():
    """The hybrid controller clips a grasp target into ``cell.box`` before planning the rehang;
    the real cell's is its controller's ``ur10e.workspace_*`` (none before it starts)."""
    import types

    from diffusion_policy.env.real.real_cell import RealCell
    from diffusion_policy.env.real.ur10e_controller import RobotConfig

    cell = RealCell(dict(robot="sim", cameras=[{"key": "eye_in_hand_rgb"}], obs_hw=[64, 64]))
    assert cell.box is None
    cell.robot = types.SimpleNamespace(cfg=RobotConfig.from_dict(
        {"workspace_low_m": [0.45, -0.2, 0.2], "workspace_high_m": [0.8, 0.2, 0.45]}))
    np.testing.assert_allclose(np.clip([1.7, 0.0, 0.3], cell.box.low, cell.box.high), [0.8, 0.0, 0.3])
