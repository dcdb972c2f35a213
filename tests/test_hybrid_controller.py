"""HybridController on the kinematic fake cell: where the pick phase ends (the stable-grasp
detector firing inside a chunk, its count carrying across chunks, the time budget) and what the
controller makes of the cell's verdict. Scripted chunks, no policy, no physics: each test knows
exactly which steps must reach the cell."""
from __future__ import annotations

import numpy as np
import pytest

from diffusion_policy.action import RehangConfig, RehangTrajectory
from diffusion_policy.control.hybrid import HybridController
from kinematic_fake_cell import HOME_M, KinematicFakeCell

OPEN, RIGHT, BOTH = (0.0, 0.0), (0.0, 1.0), (1.0, 1.0)


class SpyCell(KinematicFakeCell):
    """The fake cell, recording every ``exec_actions`` call (rows as given)."""

    def __init__(self, **kw):
        self.calls = []
        super().__init__(cameras=(), **kw)

    def reset(self, seed=None, exemplar=None, **options):
        self.calls = []
        return super().reset(seed=seed, exemplar=exemplar, **options)

    def exec_actions(self, actions, timestamps):
        self.calls.append((np.array(actions, dtype=np.float64), np.array(timestamps, dtype=np.float64)))
        super().exec_actions(actions, timestamps)


class ChunkAgent:
    """Returns the given chunks in order, one per ``act``; asking for more is a test failure."""

    def __init__(self, *chunks):
        self.chunks = [np.asarray(c, dtype=np.float64) for c in chunks]
        self.n_calls = 0

    def reset(self):
        self.n_calls = 0

    def act(self, obs):
        assert self.n_calls < len(self.chunks), f"the controller asked for chunk {self.n_calls + 1}"
        chunk = self.chunks[self.n_calls]
        self.n_calls += 1
        return chunk.copy()


def chunk(*jaws, start=0):
    """Actions with these jaw bits; step i aims 1 cm further along +y (tells the steps apart)."""
    return [[HOME_M[0], HOME_M[1] + 0.01 * (start + i), HOME_M[2], *j] for i, j in enumerate(jaws)]


def pick_calls(cell, n_pick):
    """The exec_actions calls of the pick phase (the rehang follows as one call)."""
    out, rows = [], 0
    for actions, ts in cell.calls:
        if rows >= n_pick:
            break
        out.append((actions, ts))
        rows += len(actions)
    assert rows == n_pick
    return out


def test_grasp_fires_inside_a_chunk_and_the_chunk_is_cut_after_the_firing_step():
    cell = SpyCell()
    # both jaws closed from step 2: with k = 3 the detector fires at index 4 of this 8-step chunk
    c = chunk(OPEN, RIGHT, BOTH, BOTH, BOTH, BOTH, BOTH, BOTH)
    agent = ChunkAgent(c)
    r = HybridController(cell, stable_k=3, settle_s=0.0).run_episode(agent, seed=0)
    assert r.stable_grasp and agent.n_calls == 1
    assert r.n_pick_steps == 5 and r.pick_time_s == pytest.approx(5 * cell.control_dt_s)
    (sent, ts), = pick_calls(cell, 5)
    np.testing.assert_array_equal(sent, np.asarray(c[:5]))  # steps 5..7 never reached the cell
    np.testing.assert_allclose(np.diff(ts), cell.control_dt_s)
    assert r.grasp_pos == pytest.approx(c[4][:3])  # the rehang starts from the firing step
    assert [row[1:] for row in r.commanded_jaws[:5]] == [list(j) for j in
                                                         (OPEN, RIGHT, BOTH, BOTH, BOTH)]
    # then the scripted rehang, one call, from the firing step's target
    _, rehang = RehangTrajectory(c[4][:3], RehangConfig()).sample(cell.control_dt_s)
    assert len(cell.calls) == 2
    np.testing.assert_allclose(cell.calls[1][0], rehang)


def test_stable_grasp_count_carries_across_chunk_boundaries():
    cell = SpyCell()
    # counts 0,1 | 2,0 | 1,2 | 3: an open step resets it, a chunk boundary does not
    agent = ChunkAgent(chunk(OPEN, BOTH), chunk(BOTH, RIGHT, start=2), chunk(BOTH, BOTH, start=4),
                       chunk(BOTH, OPEN, start=6))
    r = HybridController(cell, stable_k=3, settle_s=0.0).run_episode(agent, seed=0)
    assert r.stable_grasp and agent.n_calls == 4
    assert r.n_pick_steps == 7
    assert [len(a) for a, _ in pick_calls(cell, 7)] == [2, 2, 2, 1]  # the last chunk cut at 0 + 1
    assert r.grasp_pos == pytest.approx([HOME_M[0], HOME_M[1] + 0.06, HOME_M[2]])


def test_time_budget_truncates_the_chunk_and_ends_in_timeout():
    cell = SpyCell()  # 10 Hz: a 1.0 s budget is 10 steps
    # the third chunk would fire at its index 3, past the budget: the cut comes first
    agent = ChunkAgent(chunk(OPEN, OPEN, OPEN, OPEN), chunk(RIGHT, RIGHT, RIGHT, RIGHT),
                       chunk(RIGHT, BOTH, BOTH, BOTH))
    r = HybridController(cell, max_pick_time_s=1.0, stable_k=3, settle_s=0.0).run_episode(agent,
                                                                                          seed=0)
    assert not r.stable_grasp and agent.n_calls == 3
    assert (r.success, r.failure_reason) == (False, "timeout")
    assert r.n_pick_steps == 10 and r.pick_time_s == pytest.approx(1.0)
    assert [len(a) for a, _ in cell.calls] == [4, 4, 2]  # no rehang after a timeout
    assert r.grasp_pos is None


class VerdictCell(SpyCell):
    """The fake cell reporting a fixed verdict."""

    def __init__(self, verdict, **kw):
        self.verdict = verdict
        super().__init__(**kw)

    def info(self):
        return {**super().info(), **self.verdict}


def _grasp_episode(cell):
    agent = ChunkAgent(chunk(BOTH, BOTH, BOTH))
    return HybridController(cell, stable_k=3, settle_s=0.0).run_episode(agent, seed=0)


def test_the_cells_verdict_is_the_episode_result():
    r = _grasp_episode(VerdictCell(dict(success=True, failure_reason=None)))
    assert r.stable_grasp and (r.success, r.failure_reason) == (True, None)
    r = _grasp_episode(VerdictCell(dict(success=False, failure_reason="not_hung")))
    assert (r.success, r.failure_reason) == (False, "not_hung")


def test_cell_reporting_success_with_a_failure_reason_is_an_error():
    cell = VerdictCell(dict(success=True, failure_reason="dropped_in_transfer"))
    with pytest.raises(RuntimeError, match=r"cell VerdictCell reported success=True with "
                                           r"failure_reason='dropped_in_transfer': a bug in the cell"):
        _grasp_episode(cell)


class PathSpyCell(SpyCell):
    """A cell that plays checked paths as such (as the real cell does): ``exec_path`` recorded
    apart from ``exec_actions``."""

    path_dt_s = 0.02

    def reset(self, seed=None, exemplar=None, **options):
        self.paths = []
        return super().reset(seed=seed, exemplar=exemplar, **options)

    def exec_path(self, actions, timestamps):
        self.paths.append((np.array(actions, dtype=np.float64), np.array(timestamps, dtype=np.float64)))
        KinematicFakeCell.exec_actions(self, actions, timestamps)


def test_the_rehang_goes_to_a_cells_exec_path_sampled_at_its_path_period(monkeypatch):
    """A cell with ``exec_path`` gets the whole rehang there, sampled every ``path_dt_s`` (the real
    cell's controller then plays it under the checked-path envelope), planned once, in a thread,
    as soon as the firing step was scheduled (a real cell's clock runs while it plans); the pick's
    targets still go to ``exec_actions``. A cell without it gets the rehang through
    ``exec_actions`` at its control period, planned after the pick, as before."""
    import threading

    from diffusion_policy.control import hybrid

    planned_in = []

    class Recorded(RehangTrajectory):
        def __init__(self, *a, **k):
            planned_in.append(threading.current_thread().name)
            super().__init__(*a, **k)

    monkeypatch.setattr(hybrid, "RehangTrajectory", Recorded)
    held = [[HOME_M[0], HOME_M[1], HOME_M[2], *BOTH]] * 3  # closes and holds still (the expert)
    cfg = RehangConfig(profile="timed", swing_period_s=0.9)
    cell = PathSpyCell()
    r = HybridController(cell, rehang=cfg).run_episode(ChunkAgent(held), seed=0)
    assert r.stable_grasp and len(cell.paths) == 1
    assert planned_in == ["rehang-plan"]  # from the first closed step, while the detector counted
    planned_in.clear()
    r = HybridController(cell, rehang=cfg).run_episode(ChunkAgent(chunk(BOTH, BOTH, BOTH)), seed=0)
    # moving on while closed, the plan still running: one planning thread at a time, so the
    # grasp (the last target) is planned after the pick
    assert planned_in == ["rehang-plan", threading.current_thread().name]
    assert r.stable_grasp and len(cell.paths) == 1
    actions, ts = cell.paths[0]
    expect_t, expect_a = RehangTrajectory(r.grasp_pos, cfg).sample(0.02)
    assert np.allclose(np.diff(ts[:-1]), 0.02) and len(ts) == len(expect_t)
    assert np.allclose(actions, expect_a)
    assert sum(len(a) for a, _ in cell.calls) == 3  # the pick only
    plain = SpyCell()
    r2 = HybridController(plain, rehang=cfg).run_episode(ChunkAgent(chunk(BOTH, BOTH, BOTH)), seed=0)
    assert planned_in[2:] == [threading.current_thread().name]  # the plain cell: after the pick
    rehang_calls = plain.calls[1:]
    assert len(rehang_calls) == 1
    assert np.allclose(np.diff(rehang_calls[0][1][:-1]), plain.control_dt_s)
    # the same move from the same grasp, only sampled at the plain cell's control period
    assert np.allclose(r2.grasp_pos, r.grasp_pos)
    assert np.allclose(rehang_calls[0][0],
                       RehangTrajectory(r2.grasp_pos, cfg).sample(plain.control_dt_s)[1])


def test_the_rehang_starts_where_the_cell_sent_the_arm_not_at_a_wild_policy_target():
    """An untrained policy may close both jaws at a target far outside the workspace: the cell
    clips it into its box, and the rehang is planned from there (cell v3's timed planner refuses
    a point out of the UR10e's reach, which a raw 1.7 m target is)."""
    from diffusion_policy.env.sim import make_sim_cell

    class Wild:
        def reset(self):
            pass

        def act(self, obs):
            return np.array([[1.7, 0.0, 0.3, 1.0, 1.0]])

    cell = make_sim_cell({"exemplar": "chi_1", "cameras": []})
    try:
        r = HybridController(cell, max_pick_time_s=2.0).run_episode(Wild(), seed=1000000)
        assert r.stable_grasp and r.grasp_pos is not None
        assert cell.box.contains(r.grasp_pos) and r.grasp_pos[0] == cell.box.high[0]
    finally:
        cell.close()
