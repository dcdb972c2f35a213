"""benchmarks/cycle_time.py: the phase split it reports (pure functions; the benchmark itself runs
the simulated cell and never gates CI)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from diffusion_policy.action import RehangConfig, RehangTrajectory

_spec = importlib.util.spec_from_file_location(
    "cycle_time", Path(__file__).resolve().parents[1] / "benchmarks" / "cycle_time.py")
ct = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ct)


def _pick(n_far=5, n_near_open=4, n_closed=3, grasp=(0.8, 0.05, 0.02)):
    g = np.asarray(grasp)
    far = [np.r_[g[:2] + [0.2 - 0.03 * i, 0.0], 0.3, 0, 0] for i in range(n_far)]
    near = [np.r_[g[:2] + [0.01, 0.0], 0.3 - 0.07 * i, 0, 0] for i in range(n_near_open)]
    closed = [np.r_[g, 1, 0]] + [np.r_[g, 1, 1]] * (n_closed - 1)
    return np.array(far + near + closed)


def test_pick_phases_split_at_the_circle_and_the_first_close():
    ph = ct.pick_phases(_pick(), dt=0.1, near_m=0.03)
    assert ph == pytest.approx({"approach": 0.5, "descent": 0.4, "close": 0.3})
    # a pick that leaves the circle again: the approach lasts until it is inside for good
    a = _pick()
    a[6, 0] += 0.1
    assert ct.pick_phases(a, 0.1, 0.03)["approach"] == pytest.approx(0.7)


def test_close_targets_are_the_commanded_heights_from_the_first_close_on():
    a = _pick(grasp=(0.8, 0.05, 0.02))
    a[-2, 2] = 0.024  # one jittered target while the jaws close
    ct_ = ct.close_targets(a)
    z = [0.02, 0.024, 0.02]
    assert ct_ == pytest.approx({"close_z_m": np.mean(z), "close_z_std_m": np.std(z)})
    s = ct.summarize([{**ct.episode_timing(
        {"exemplar": "chi_1", "seed": 1, "success": False, "stable_grasp": True, "pick_time_s": 1.2,
         "grasp_pos": [0.8, 0.05, 0.02]}, a, 0.1, RehangConfig(), 0.03)}])
    assert s["chi_1"]["median_close_z_m"] == pytest.approx(np.mean(z))  # dropped grasps count


def test_rehang_phases_add_up_to_the_trajectory():
    cfg = RehangConfig()
    traj = RehangTrajectory((0.8, 0.0, 0.03), cfg)
    ph = ct.rehang_phases((0.8, 0.0, 0.03), cfg)
    assert sum(ph.values()) == pytest.approx(traj.duration_s)
    assert ph["release"] == pytest.approx(cfg.release_dwell_s) and ph["hook"] >= cfg.hook_dwell_s


def test_summary_counts_failures_in_success_but_times_only_successes():
    cfg = RehangConfig()
    rec = {"exemplar": "chi_1", "seed": 1, "success": True, "stable_grasp": True, "pick_time_s": 1.2,
           "grasp_pos": [0.8, 0.05, 0.02]}
    ok = ct.episode_timing(rec, _pick(), 0.1, cfg, 0.03)
    bad = ct.episode_timing({**rec, "seed": 2, "success": False, "stable_grasp": False,
                             "failure_reason": "timeout", "pick_time_s": 15.0}, np.zeros((0, 5)), 0.1, cfg, 0.03)
    assert ok["cycle_s"] == pytest.approx(1.2 + ok["lift"] + ok["transfer"] + ok["hook"])
    s = ct.summarize([ok, bad])
    assert s["chi_1"]["success"] == 0.5 and s["all"]["n"] == 2
    assert s["chi_1"]["median_cycle_s"] == pytest.approx(ok["cycle_s"])


def test_episodes_are_split_by_how_far_above_the_hock_the_pads_closed_on_the_worse_leg():
    def ep(success, left_mm, right_mm=None):
        pads = {"left": left_mm / 1000}
        if right_mm is not None:
            pads["right"] = right_mm / 1000
        return {"exemplar": "chi_1", "success": success, "pads_above_hock_m": pads}

    bins = ct.by_pads_above_hock([ep(True, 2.0, 2.5), ep(True, -5.0, 3.0), ep(False, 2.0, 9.0),
                                  ep(True, 4.0, 1.0), ep(False, 7.0, 2.0), ep(False, 8.0)])
    assert bins == {"<=3 mm": {"n": 2, "success": 2}, "3-6 mm": {"n": 1, "success": 1},
                    ">6 mm": {"n": 2, "success": 0}}  # one leg held: not counted


def test_verdicts_hold_each_agent_to_its_own_targets():
    row = {"median_cycle_s": 5.5, "p90_cycle_s": 5.9, "success": 0.96}
    res = {"scripted": {"target": "scripted", "summary": {"chi_1": row, "all": row}},
           "latest": {"target": "run/latest.ckpt", "summary": {"chi_1": row, "all": row}}}
    expert, learned = ct.verdicts(res)
    assert "scripted expert" in expert and expert.split(": ")[-1].startswith("FAIL (0/1")
    assert "learned policy" in learned and "PASS (1/1" in learned


def test_the_judge_times_a_cycle_on_either_cell_clock_and_the_comparison_pairs_seeds():
    # sim cell: the first command is stamped one period after the start (t = 0.1), the jaws open
    # at the shackle at 14.0 s -> a 14.0 s cycle; a real cell stamps on its own clock, and the sim
    # hardware says which real-clock time its t = 0 was
    sim = {"commanded_jaws": [[0.1, 0, 0], [0.2, 0, 0]], "info": {"release_time_s": 14.0}}
    assert ct.judge_cycle_s(sim, 0.1) == pytest.approx(14.0)
    real = {"commanded_jaws": [[1000.6, 0, 0]],
            "info": {"sim_info": {"release_time_s": 15.5, "clock_at_sim_zero_s": 1000.0}}}
    assert ct.judge_cycle_s(real, 0.1) == pytest.approx(15.5 - 0.5)
    assert ct.judge_cycle_s({"commanded_jaws": [[0.1, 0, 0]], "info": {}}, 0.1) is None

    def ep(ex, seed, ok, t):
        return {"exemplar": ex, "seed": seed, "success": ok, "released_s": t,
                "realtime_slip_s": 0.0}

    sims = [ep("chi_1", 1, True, 10.0), ep("chi_1", 2, True, 10.0), ep("chi_2", 1, False, None)]
    c = ct.compare_real(sims, [ep("chi_1", 1, True, 10.5), ep("chi_1", 2, True, 10.9),
                               ep("chi_2", 1, True, 12.0)])
    assert (c["n"], c["n_both"], c["n_success_sim"], c["n_success_real"]) == (3, 2, 2, 3)
    assert c["median_diff"] == pytest.approx(0.07) and c["max_abs_episode_diff"] == pytest.approx(0.09)
    assert c["within"]
    c = ct.compare_real(sims, [ep("chi_1", 1, True, 10.5), ep("chi_1", 2, True, 11.2)])
    assert not c["within"]  # one episode 12 % slower fails it, though the median is within
    assert not ct.compare_real(sims, [ep("chi_1", 1, False, None)])["within"]


def test_the_speed_sweep_hands_every_expert_flag_to_the_picks(monkeypatch, tmp_path):
    """rehang_speed_sweep.py builds cycle_time's arguments itself: each --expert-* flag must reach
    the expert (a flag dropped there would sweep v2's expert and record the flag as used)."""
    import sys as _sys

    _sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    monkeypatch.setitem(_sys.modules, "cycle_time", ct)
    spec = importlib.util.spec_from_file_location(
        "rehang_speed_sweep", Path(__file__).resolve().parents[1] / "benchmarks" / "rehang_speed_sweep.py")
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    seen = []

    def fake_run_agent(target, ns):
        seen.append(ct.expert_kwargs(ns))
        # the parsed cell overrides run_agent reads (the sweep once passed only the raw --cell)
        assert ns.cell_cfg["rehang"] == {"profile": "timed", "swing_period_s": 0.9, "speed_scale": 0.5}
        assert ns.cell_cfg["max_step_m"] == 0.12
        t = {"exemplar": "chi_1", "seed": 1, "success": True, "pads_above_hock_m": {}}
        return "scripted", [t], 0.0

    monkeypatch.setattr(ct, "run_agent", fake_run_agent)
    monkeypatch.setattr(sweep, "_plot", lambda rows, path: None)
    flags = ["--expert-speed", "3", "--expert-pace", "flowing", "--expert-grasp-height", "lower_hock"]
    assert sweep.main(["--scales", "0.5", "--n", "1", "--no-segments", "--out", str(tmp_path)] + flags) == 0
    assert seen == [{"speed_scale": 3.0, "pace": "flowing", "grasp_height": "lower_hock"}]
    import json

    rec = json.loads((tmp_path / "sweep.json").read_text())
    assert rec["expert_grasp_height"] == "lower_hock" and rec["expert_pace"] == "flowing"


def test_a_latched_fault_on_the_real_stack_ends_its_episodes_and_keeps_them(monkeypatch, capsys):
    """A protective stop latches the real cell (its next reset raises CellNotReady until the
    operator recovers it): the benchmark must stop its real-cell episodes there and keep what it
    recorded, not lose the whole run to the next reset."""
    import argparse

    import diffusion_policy.control.hybrid as hybrid
    import diffusion_policy.env.real.real_cell as real_cell
    import diffusion_policy.env.real.sim_hardware as sim_hardware

    class FakeCell:
        control_dt_s, sim = 0.1, None

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    episodes = iter([[], ["protective_stop"], []])

    class FakeController:
        def __init__(self, cell, cfg):
            pass

        def run_episode(self, agent, seed, reset_options):
            faults = next(episodes)

            class R:
                pick_time_s = 2.0

                @staticmethod
                def to_dict():
                    return {"commanded_jaws": [[0.1, 0, 0]],
                            "info": {"faults": faults, "sim_info": {
                                "success": not faults, "failure_reason": "collision" if faults else None,
                                "realtime_slip_s": 0.0, "release_time_s": 5.0}}}
            return R()

    monkeypatch.setattr(real_cell, "RealCell", lambda cfg: FakeCell())
    monkeypatch.setattr(hybrid, "HybridController", FakeController)
    monkeypatch.setattr(sim_hardware, "WithGroundTruth", lambda expert, sim: expert)
    args = argparse.Namespace(exemplars=["chi_1"], seeds="test", seed=None, cell_cfg={}, real_cfg={},
                              max_pick_time=15.0, no_progress=True, expert_speed=None,
                              expert_pace=None, expert_grasp_height=None)
    out = ct.run_real_cell(args, 3)
    assert [r["faults"] for r in out] == [[], ["protective_stop"]]  # the third is not run
    assert out[0]["success"] and not out[1]["success"] and out[1]["failure_reason"] == "collision"
    assert "its other 1 episode(s) are not run" in capsys.readouterr().out


def test_set_hands_policy_overrides_to_the_checkpoint_only(monkeypatch, tmp_path, capsys):
    """--set KEY=VALUE (as eval_sim's) reaches the checkpoint's agent spec and not the scripted
    expert's; a malformed pair, or one without --checkpoint, is a one-line usage error."""
    import diffusion_policy.env_runner.sim_runner as sim_runner

    seen = []

    def agent_spec(self, policy, policy_overrides=None):
        seen.append((str(policy), policy_overrides))
        raise ValueError("stop here")  # main() turns it into exit code 2

    monkeypatch.setattr(sim_runner, "checkpoint_task_info", lambda path: {"cell": {}})
    monkeypatch.setattr(sim_runner.SimRunner, "agent_spec", agent_spec)
    argv = ["--n", "1", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    assert ct.main(argv + ["--checkpoint", "run.ckpt", "--set", "num_inference_steps=100"]) == 2
    assert ct.main(argv + ["--expert"]) == 2
    assert seen == [("run.ckpt", {"num_inference_steps": 100}), ("scripted", None)]
    for bad in (["--set", "num_inference_steps"], ["--expert", "--set", "horizon=8"]):
        with pytest.raises(SystemExit) as e:
            ct.main(argv + bad)
        assert e.value.code == 2
        assert "--set" in capsys.readouterr().err.strip().splitlines()[-1]
