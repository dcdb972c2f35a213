"""The 5-D action interface: layout, jaw binarization, stable grasp, clamp, rehang trajectory."""
import numpy as np
import pytest
import torch

from diffusion_policy.action import (JAWS, POS, RehangConfig, RehangTrajectory,
                                     StableGraspDetector, WorkspaceBox, binarize_action,
                                     binarize_jaws, merge_action, split_action,
                                     trapezoid_duration)


def test_split_merge_numpy_and_torch():
    a = np.arange(10, dtype=np.float32).reshape(2, 5)
    pos, jaws = split_action(a)
    assert pos.shape == (2, 3) and jaws.shape == (2, 2)
    np.testing.assert_array_equal(merge_action(pos, jaws), a)
    t = torch.from_numpy(a)
    tp, tj = split_action(t)
    assert torch.equal(merge_action(tp, tj), t)
    with pytest.raises(ValueError, match="expected 5"):
        split_action(np.zeros((2, 4)))


def test_binarize_rule_is_sigmoid_half():
    logits = np.array([-3.0, -1e-6, 0.0, 1e-6, 2.0])
    expected = (1 / (1 + np.exp(-logits)) > 0.5).astype(float)
    np.testing.assert_array_equal(binarize_jaws(logits, "logit"), expected)
    np.testing.assert_array_equal(binarize_jaws(torch.tensor(logits), "normalized").numpy(),
                                  expected)
    np.testing.assert_array_equal(binarize_jaws(np.array([0.2, 0.7]), "prob"), [0, 1])
    a = np.array([[0.5, 0.1, 0.3, 0.9, -0.4]])
    b = binarize_action(a)
    np.testing.assert_array_equal(b[:, POS], a[:, POS])
    np.testing.assert_array_equal(b[:, JAWS], [[1, 0]])
    assert a[0, 3] == 0.9  # input untouched
    with pytest.raises(ValueError, match="unknown jaw form"):
        binarize_jaws(logits, "sigmoid")


def test_stable_grasp_detector():
    d = StableGraspDetector(k=3)
    seq = [(1, 0), (1, 1), (1, 1), (0, 1), (1, 1), (1, 1), (1, 1)]
    fired = [d.update(j) for j in seq]
    assert fired == [False, False, False, False, False, False, True]
    d.reset()
    assert not d.fired
    chunk = np.zeros((8, 5))
    chunk[2:, JAWS] = 1
    assert d.first_fire_index(chunk) == 4
    d.reset()
    d.update((1, 1))
    d.update((1, 1))
    assert d.first_fire_index(chunk[:1]) is None  # first step open: resets the count
    d.reset()
    d.update((1, 1))
    d.update((1, 1))
    assert d.first_fire_index(np.array([[0, 0, 0, 1, 1]])) == 0  # count carries across chunks


def test_workspace_clamp_counts():
    box = WorkspaceBox([0, 0, 0], [1, 1, 1], max_step_m=0.1)
    prev = np.array([0.5, 0.5, 0.5])
    np.testing.assert_allclose(box.clamp([0.55, 0.5, 0.5], prev), [0.55, 0.5, 0.5])
    out = box.clamp([1.5, 0.5, 0.5], prev)
    np.testing.assert_allclose(out, [0.6, 0.5, 0.5])  # step-limited, then inside the box
    assert box.report.n_step_limited == 1
    np.testing.assert_allclose(box.clamp([2.0, 0.5, 0.5]), [1.0, 0.5, 0.5])
    assert box.report.n_box_clamped == 1
    np.testing.assert_allclose(box.clamp([np.nan, 0, 0], prev), prev)
    np.testing.assert_allclose(box.clamp([np.inf, 0, 0], prev), prev)
    assert box.report.n_rejected == 2 and box.report.n_calls == 5
    act = box.clamp_action([0.5, 0.5, 0.5, 0.7, np.nan], prev)
    np.testing.assert_allclose(act, [0.5, 0.5, 0.5, 1, 0])
    with pytest.raises(ValueError, match="low < high"):
        WorkspaceBox([0, 0, 1], [1, 1, 0])


def test_rehang_waypoints_and_limits():
    cfg = RehangConfig(shackle_pos_m=(0.3, -0.5, 0.8), lift_m=0.1, transfer_z_m=0.9,
                       max_speed_mps=0.3, lift_speed_mps=0.05, max_accel_mps2=0.6)
    grasp = np.array([0.7, 0.1, 0.05])
    traj = RehangTrajectory(grasp, cfg)
    wp = traj.waypoints
    assert wp.shape == (7, 5) and traj.names[0] == "lift" and traj.names[5] == "release"
    np.testing.assert_allclose(wp[0, POS], grasp + [0, 0, 0.1])  # lift straight up
    assert wp[0, 2] - grasp[2] >= 0.05  # the paper's success lift
    np.testing.assert_allclose(wp[4, POS], cfg.shackle_pos_m)  # hook at the shackle
    np.testing.assert_array_equal(wp[:5, JAWS], 1)  # closed until the release
    np.testing.assert_array_equal(wp[5:, JAWS], 0)
    dt = 0.1
    times, acts = traj.sample(dt)
    assert acts.shape == (len(times), 5)
    np.testing.assert_allclose(acts[-1], wp[-1])
    np.testing.assert_allclose(times[-1], traj.duration_s, atol=dt)
    # speed limits: lift segment slower than the rest; nothing faster than max speed
    fine_t = np.arange(0, traj.duration_s, 0.001)
    p = traj.at(fine_t)[:, POS]
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.001
    assert speed.max() <= cfg.max_speed_mps * 1.01
    t_lift = traj.waypoint_times_s[0]
    assert speed[fine_t[:-1] < t_lift].max() <= cfg.lift_speed_mps * 1.01
    accel = np.abs(np.diff(speed)) / 0.001
    assert np.percentile(accel, 99.5) <= cfg.max_accel_mps2 * 1.05
    # every waypoint is visited
    for i, tw in enumerate(traj.waypoint_times_s):
        np.testing.assert_allclose(traj.at(tw)[0, POS], wp[i, POS], atol=1e-9)
    # the jaws open only once the hook is reached
    opened = fine_t[np.argmax(traj.at(fine_t)[:, 3] == 0)]
    assert opened >= traj.waypoint_times_s[4] - 1e-9
    # the arm holds the hook, jaws closed, for hook_dwell_s before they open
    t_hook_reached = traj.waypoint_times_s[3] + trapezoid_duration(
        float(np.linalg.norm(wp[4, POS] - wp[3, POS])), cfg.max_speed_mps, cfg.max_accel_mps2)
    held = traj.at(np.linspace(t_hook_reached, traj.waypoint_times_s[4] - 1e-6, 20))
    np.testing.assert_allclose(held[:, POS], np.tile(wp[4, POS], (20, 1)), atol=1e-9)
    np.testing.assert_array_equal(held[:, JAWS], 1)
    np.testing.assert_allclose(traj.waypoint_times_s[4] - t_hook_reached, cfg.hook_dwell_s)
    with pytest.raises(ValueError, match="below the 50 mm"):
        RehangConfig(lift_m=0.03)
    with pytest.raises(ValueError, match=r"rehang entry='sideways'.*'above', 'side'"):
        RehangConfig(entry="sideways")
    with pytest.raises(ValueError, match=r"rehang.hook_dwell_s must be >= 0"):
        RehangConfig(hook_dwell_s=-1)


def test_side_entry_rehang_slides_in_above_the_plates_then_sets_down():
    s, off, c = np.array([0.35, -0.45, 0.75]), np.array([0.12, 0.0, 0.0]), 0.01
    cfg = RehangConfig(shackle_pos_m=tuple(s), transfer_z_m=0.9, approach_offset_m=tuple(off),
                       hook_clearance_m=c, entry="side")
    traj = RehangTrajectory([0.7, 0.1, 0.05], cfg)
    wp = {n: traj.waypoints[i, POS] for i, n in enumerate(traj.names)}
    up = np.array([0.0, 0.0, c])
    np.testing.assert_allclose(wp["transfer"], s + off + up)  # in front of the mouth, entry height
    np.testing.assert_allclose(wp["approach"], s + up)  # slid in, above the plates
    np.testing.assert_allclose(wp["hook"], s)  # set down
    # between transfer and approach the legs move horizontally only; then straight down
    t = traj.waypoint_times_s
    p = traj.at(np.linspace(t[2], t[3], 50))[:, POS]
    np.testing.assert_allclose(p[:, 1:], np.tile((s + up)[1:], (50, 1)), atol=1e-12)
    p = traj.at(np.linspace(t[3], t[4], 50))[:, POS]
    np.testing.assert_allclose(p[:, :2], np.tile(s[:2], (50, 1)), atol=1e-12)
    assert np.all(traj.at(np.linspace(t[2], t[4] - 1e-6, 50))[:, JAWS] == 1)
    # the default (from above) is unchanged: approach over the offset, hook at s
    above = RehangTrajectory([0.7, 0.1, 0.05], RehangConfig(shackle_pos_m=tuple(s), approach_offset_m=tuple(off),
                                                           hook_clearance_m=c))
    np.testing.assert_allclose(above.waypoints[3, POS], s + off + up)


def test_trapezoid_duration_short_and_long():
    assert trapezoid_duration(0.0, 1, 1) == 0
    assert np.isclose(trapezoid_duration(1.0, 1.0, 1.0), 2.0)  # triangular: 2*sqrt(1/1)
    assert np.isclose(trapezoid_duration(3.0, 1.0, 1.0), 4.0)  # 3/1 + 1/1
