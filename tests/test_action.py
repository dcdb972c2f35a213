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
    with pytest.raises(ValueError, match="below the 50 mm"):
        RehangConfig(lift_m=0.03)


def test_trapezoid_duration_short_and_long():
    assert trapezoid_duration(0.0, 1, 1) == 0
    assert np.isclose(trapezoid_duration(1.0, 1.0, 1.0), 2.0)  # triangular: 2*sqrt(1/1)
    assert np.isclose(trapezoid_duration(3.0, 1.0, 1.0), 4.0)  # 3/1 + 1/1
