"""Evaluation and demo data: Table I, the report files, PolicyAgent, SimRunner, demo generation,
eval_sim.py. Uses the real simulated cell where it is quick enough (tiny runs), and the
kinematic test fake (tests/kinematic_fake_cell.py) for the ordering/determinism checks that need
many episodes."""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from diffusion_policy.common import eval_report
from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.common.sampler import SequenceSampler

from diffusion_policy.common.preload import preload_torch_extensions

# Tests below build simulated cells in this process; triton (pulled in by diffusers) segfaults
# when first imported after MuJoCo made an EGL context, so load it at collection time.
preload_torch_extensions()

REPO = Path(__file__).resolve().parents[1]
FAKE_FACTORY = "kinematic_fake_cell:make_fake_cell"


def paper_rows():
    """The paper's Table I (diffusion policy and IBC blocks) as per-episode rows."""
    spec = [("Diffusion Policy", "Chi_1", 7, 15, 28.0), ("Diffusion Policy", "Chi_2", 20, 31, 28.0),
            ("Diffusion Policy", "Chi_3", 14, 55, 28.0), ("IBC", "Chi_1", 0, 10, 60.0),
            ("IBC", "Chi_2", 0, 10, 60.0), ("IBC", "Chi_3", 0, 10, 60.0)]
    rows = []
    for method, ex, ok, n, t in spec:
        for i in range(n):
            rows.append(dict(method=method, exemplar=ex, success=i < ok,
                             failure_reason=None if i < ok else ("timeout" if method == "IBC"
                                                                 else "slip_during_lift"),
                             time_s=t + (1.0 if i % 2 else -1.0)))
    return rows


# ----------------------------------------------------------------------------------------------
# Table I and the report (pure)
# ----------------------------------------------------------------------------------------------

def test_table_i_totals_rates_times_and_reasons_per_exemplar_and_in_every_format():
    """Aggregation and formatting of Table I on hand-made rows (laid out with the paper's
    counts): per-exemplar and Total counts, rates, mean times, failure reasons, row order, and
    the text/markdown/LaTeX renderings. It checks eval_report, not that anything reproduces the
    paper."""
    summary = eval_report.summarize(paper_rows())
    by = {(s["method"], s["exemplar"]): s for s in summary}
    total = by[("Diffusion Policy", "Total")]
    assert (total["successful"], total["failed"], total["total"]) == (41, 60, 101)
    assert total["success_rate"] == pytest.approx(41 / 101)
    assert by[("Diffusion Policy", "Chi_2")]["success_rate"] == pytest.approx(20 / 31)
    assert by[("IBC", "Total")]["successful"] == 0 and by[("IBC", "Total")]["total"] == 30
    assert by[("Diffusion Policy", "Chi_1")]["exec_time_s"] == pytest.approx((8 * 27 + 7 * 29) / 15)
    assert by[("Diffusion Policy", "Chi_3")]["failure_reasons"] == {"slip_during_lift": 41}
    # order: exemplars of a method then its Total
    assert [s["exemplar"] for s in summary[:4]] == ["Chi_1", "Chi_2", "Chi_3", "Total"]
    text = eval_report.format_table_i(summary)
    assert "40.59%" in text and "64.52%" in text and "46.67%" in text
    assert "| Diffusion Policy | Chi_1 | 46.67% | 7 | 8 | 15 | 27.9 s |" in \
        eval_report.format_table_i(summary, "markdown")
    assert r"\textbf{40.59\%}" in eval_report.format_table_i(summary, "latex")


def test_print_table_i_and_failure_counts(capsys):
    eval_report.print_table_i(paper_rows(), title="Table I")
    out = capsys.readouterr().out
    assert out.startswith("Table I")
    assert "slip_during_lift" in out and "timeout" in out
    counts = eval_report.failure_counts(paper_rows())
    assert counts["IBC"] == {"Chi_1": {"timeout": 10}, "Chi_2": {"timeout": 10},
                             "Chi_3": {"timeout": 10}}


def test_rows_are_validated_with_one_clear_line():
    with pytest.raises(ValueError, match="row 1 has no 'exemplar'"):
        eval_report.summarize([dict(method="m", exemplar="a", success=True),
                               dict(method="m", success=False)])
    with pytest.raises(ValueError, match="'success' is 'maybe'"):
        eval_report.summarize([dict(method="m", exemplar="a", success="maybe")])
    # string booleans (CSV/JSONL logs) and alternative time names are accepted
    rows = eval_report.normalize_rows([dict(method="m", exemplar="a", success="true", time=3),
                                       dict(method="m", exemplar="a", success="0")])
    assert rows[0]["success"] is True and rows[0]["time_s"] == 3.0
    assert rows[1]["failure_reason"] == "unknown" and math.isnan(rows[1]["time_s"])


def test_write_report_files(tmp_path):
    timelines = [dict(label="ep0", commanded_t=[0.1, 0.2, 0.3], commanded=[[0, 0], [0, 1], [1, 1]],
                      applied_t=[0.1, 0.2, 0.3], applied=[[0, 0], [0, 0], [0, 1]], grasp_t=0.3)]
    paths = eval_report.write_report(paper_rows(), tmp_path, timelines=timelines,
                                     metadata=dict(note="hand-made"))
    for name in ("results.json", "episodes.csv", "summary.csv", "table_i.txt", "table_i.md",
                 "table_i.tex", "success_failure.png", "failure_reasons.png", "jaw_timeline.png"):
        assert (tmp_path / name).is_file(), name
    for png in ("success_failure.png", "failure_reasons.png", "jaw_timeline.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["metadata"]["note"] == "hand-made"
    assert len(res["episodes"]) == 131
    assert res["summary"][3]["successful"] == 41
    with open(tmp_path / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == 131 and episodes[0]["method"] == "Diffusion Policy"
    with open(tmp_path / "summary.csv") as f:
        summary = list(csv.DictReader(f))
    assert summary[3]["exemplar"] == "Total" and summary[3]["total"] == "101"
    assert not list(tmp_path.glob(".*.tmp")), "temporary files left behind"
    assert set(paths) >= {"results_json", "episodes_csv", "jaw_timeline_png"}


def test_eval_report_cli_reads_a_jsonl_trial_log(tmp_path):
    log = tmp_path / "trials.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in paper_rows()[:15]) + "\n")
    out = subprocess.run([sys.executable, "-m", "diffusion_policy.common.eval_report", str(log),
                          "-o", str(tmp_path / "rep")], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "46.67%" in out.stdout and (tmp_path / "rep" / "results.json").is_file()
    log.write_text('{"method": "m", "exemplar": "a", "success": true}\nnot json\n')
    bad = subprocess.run([sys.executable, "-m", "diffusion_policy.common.eval_report", str(log)],
                         capture_output=True, text=True, cwd=REPO)
    assert bad.returncode != 0 and "trials.jsonl:2" in bad.stderr


# ----------------------------------------------------------------------------------------------
# PolicyAgent
# ----------------------------------------------------------------------------------------------

SHAPE_META = {"obs": {"eye_in_hand_rgb": {"shape": [3, 16, 16], "type": "rgb"},
                      "robot_joint_pos": {"shape": [6], "type": "low_dim"},
                      "jaw_state": {"shape": [2], "type": "low_dim"}},
              "action": {"shape": [5]}}


class TinyPolicy(torch.nn.Module):
    """Policy-protocol object: action from the mean image brightness and the joints."""

    n_obs_steps = 2

    def __init__(self, n_action_steps=4, jaw_values=(0.3, 0.7)):
        super().__init__()
        self.n_action_steps = n_action_steps
        self.jaw_values = jaw_values
        self.lin = torch.nn.Linear(6, 3)
        self.n_resets = 0
        self.seen = None

    def reset(self):
        self.n_resets += 1

    def predict_action(self, obs):
        self.seen = {k: (tuple(v.shape), v.dtype, torch.is_inference_mode_enabled())
                     for k, v in obs.items()}
        b = obs["robot_joint_pos"].shape[0]
        pos = self.lin(obs["robot_joint_pos"][:, -1]) + obs["eye_in_hand_rgb"].mean()
        pos = pos[:, None].expand(b, self.n_action_steps, 3)
        jaws = torch.tensor(self.jaw_values).expand(b, self.n_action_steps, 2)
        act = torch.cat([pos, jaws], dim=-1)
        return {"action": act, "action_pred": act}


def cell_like_obs(t=3):
    rng = np.random.default_rng(0)
    return {"eye_in_hand_rgb": rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8),
            "left_rgb": np.zeros((t, 16, 16, 3), np.uint8),  # not in shape_meta: ignored
            "robot_joint_pos": rng.normal(size=(t, 6)).astype(np.float32),
            "jaw_state": np.zeros((t, 2), np.float32), "timestamp": np.arange(t, dtype=float)}


def test_policy_agent_shapes_binarization_and_reset():
    from diffusion_policy.control.policy_agent import PolicyAgent
    from diffusion_policy.env.base import PickAgent

    policy = TinyPolicy(n_action_steps=4, jaw_values=(0.3, 0.7))
    agent = PolicyAgent(policy, SHAPE_META)
    assert isinstance(agent, PickAgent)
    chunk = agent.act(cell_like_obs(t=3))
    assert isinstance(chunk, np.ndarray) and chunk.shape == (4, 5)
    assert np.all(np.isfinite(chunk))
    np.testing.assert_array_equal(chunk[:, 3:], np.tile([0.0, 1.0], (4, 1)))
    # the policy saw a batch of one, the last n_obs_steps frames, images CHW float, under
    # inference mode; keys outside shape_meta were dropped
    assert policy.seen == {"eye_in_hand_rgb": ((1, 2, 3, 16, 16), torch.float32, True),
                           "robot_joint_pos": ((1, 2, 6), torch.float32, True),
                           "jaw_state": ((1, 2, 2), torch.float32, True)}
    agent.reset()
    assert policy.n_resets == 1


def test_policy_agent_errors_are_clear():
    from diffusion_policy.control.policy_agent import PolicyAgent

    agent = PolicyAgent(TinyPolicy(), SHAPE_META)
    obs = cell_like_obs()
    del obs["jaw_state"]
    with pytest.raises(KeyError, match="jaw_state"):
        agent.act(obs)
    with pytest.raises(ValueError, match="n_obs_steps=2"):
        agent.act(cell_like_obs(t=1))
    with pytest.raises(ValueError, match="shape_meta"):
        PolicyAgent(torch.nn.Linear(1, 1))


# ----------------------------------------------------------------------------------------------
# Demo plan (pure): which seeds are attempted and kept
# ----------------------------------------------------------------------------------------------

class _InstantPool:
    """Runs tasks on a deterministic outcome table, handles resolved out of submission order."""

    def __init__(self, outcome):
        self.outcome = outcome

    def submit(self, task):
        result = {"record": {"success": self.outcome(task.exemplar, task.seed)}}

        class H:
            def get(self_inner):
                return result
        return H()


@pytest.mark.parametrize("window", [1, 3, 8])
def test_demo_plan_keeps_first_successes_in_order_whatever_the_window(window):
    from diffusion_policy.scripts.generate_sim_demos import DemoPlan, collect_demos, split_quota

    quota = split_quota(7, ["chi_1", "chi_2", "chi_3"])
    assert quota == {"chi_1": 3, "chi_2": 2, "chi_3": 2}
    plan = DemoPlan(quota, {"chi_1": 0, "chi_2": 100, "chi_3": 200}, max_attempts=50)
    fails = lambda ex, seed: seed % 3 == 1 or (ex == "chi_3" and seed < 204)  # noqa: E731
    discarded = []
    kept = [(t.exemplar, t.seed, n) for t, _, n in collect_demos(
        _InstantPool(lambda ex, s: not fails(ex, s)), plan, window,
        on_discard=lambda t, rec: discarded.append((t.exemplar, t.seed)))]
    assert kept == [("chi_1", 0, 1), ("chi_1", 2, 2), ("chi_1", 3, 1), ("chi_2", 101, 2),
                    ("chi_2", 102, 1), ("chi_3", 204, 5), ("chi_3", 206, 2)]
    assert plan.attempts == {"chi_1": 4, "chi_2": 3, "chi_3": 7}
    assert sorted(discarded) == [("chi_1", 1), ("chi_2", 100), ("chi_3", 200), ("chi_3", 201),
                                 ("chi_3", 202), ("chi_3", 203), ("chi_3", 205)]


def test_demo_plan_gives_up_after_max_attempts():
    from diffusion_policy.scripts.generate_sim_demos import DemoPlan, collect_demos

    plan = DemoPlan({"chi_1": 2, "chi_2": 1}, {"chi_1": 0, "chi_2": 0}, max_attempts=4)
    kept = list(collect_demos(_InstantPool(lambda ex, s: ex == "chi_2"), plan, 4))
    assert [(t.exemplar, t.seed) for t, _, _ in kept] == [("chi_2", 0)]
    assert plan.attempts == {"chi_1": 4, "chi_2": 1} and plan.done


# ----------------------------------------------------------------------------------------------
# SimRunner on the kinematic test fake (fast): order, workers, training metrics
# ----------------------------------------------------------------------------------------------

def _fake_runner(tmp_path, **kw):
    from diffusion_policy.env_runner.sim_runner import SimRunner

    args = dict(cell={"cameras": ["eye_in_hand_rgb"], "image_hw": [16, 16]},
                exemplars=["chi_1", "chi_2"], n_episodes_per_exemplar=3, seed=100_005,
                cell_factory=FAKE_FACTORY, progress=False, output_dir=str(tmp_path))
    args.update(kw)
    return SimRunner(**args)


def test_runner_records_do_not_depend_on_worker_count(tmp_path):
    from diffusion_policy.env_runner.sim_runner import AgentSpec
    from kinematic_fake_cell import FakeCellOracleAgent

    spec = AgentSpec("agent", agent=FakeCellOracleAgent(miss_every=0))
    one = _fake_runner(tmp_path, n_workers=1).evaluate(spec)
    two = _fake_runner(tmp_path, n_workers=2).evaluate(spec)
    keys = ("exemplar", "seed", "success", "failure_reason", "time_s", "n_pick_steps")
    assert [tuple(r[k] for k in keys) for r in one["rows"]] == \
        [tuple(r[k] for k in keys) for r in two["rows"]]
    assert [(r["exemplar"], r["seed"]) for r in one["rows"]] == \
        [(ex, 100_005 + i) for ex in ("chi_1", "chi_2") for i in range(3)]
    assert all(r["success"] for r in one["rows"])
    # jaw timelines for the Fig. 5 plot: commanded right jaw closes before the left
    tl = one["timelines"][0]
    first_closed = [tl["commanded_t"][np.argmax(tl["commanded"][:, j] > 0.5)] for j in (0, 1)]
    assert first_closed[1] < first_closed[0]


def test_runner_run_gives_training_metrics_and_a_video(tmp_path):
    # a policy that never closes its left jaw: every episode times out
    runner = _fake_runner(tmp_path, n_workers=1, n_episodes_per_exemplar=2, n_videos=1,
                          shape_meta={"obs": {"eye_in_hand_rgb": {"shape": [3, 16, 16],
                                                                  "type": "rgb"},
                                              "robot_joint_pos": {"shape": [6]},
                                              "jaw_state": {"shape": [2]}},
                                      "action": {"shape": [5]}},
                          controller={"max_pick_time_s": 1.0})
    policy = TinyPolicy(n_action_steps=4, jaw_values=(0.2, 0.9))
    metrics = runner.run(policy)
    assert metrics["dev/success_rate"] == 0.0 and metrics["dev/n_episodes"] == 4
    assert metrics["dev/success_rate/chi_1"] == 0.0 and metrics["dev/failures/timeout"] == 4
    assert math.isnan(metrics["dev/mean_pick_time_s"])
    video = Path(metrics["dev/video"])
    assert video.is_file() and video.stat().st_size > 1000 and "run_0000" in str(video)
    assert policy.n_resets == 4
    again = runner.run(policy)  # the in-process cell is reused; a new run directory
    assert "run_0001" in again["dev/video"]
    # the metrics are named after the seed set the episodes ran on: a run on the test seeds
    # logs test/..., never a dev figure under a test name or the reverse
    assert not any(k.startswith("test/") for k in metrics)
    on_test = _fake_runner(tmp_path / "test_seeds", n_workers=1, n_episodes_per_exemplar=1,
                           seed_set="test", seed=None, shape_meta=runner.shape_meta,
                           controller={"max_pick_time_s": 1.0}).run(policy)
    assert on_test["test/n_episodes"] == 2 and on_test["test/failures/timeout"] == 2
    assert not any(k.startswith("dev/") for k in on_test)


@pytest.mark.timeout(180)
def test_worker_that_cannot_build_its_cell_fails_instead_of_hanging(tmp_path):
    from diffusion_policy.env_runner.sim_runner import AgentSpec
    from kinematic_fake_cell import FakeCellOracleAgent

    runner = _fake_runner(tmp_path, n_workers=2, cell={"cameras": ["top_rgb"]})
    with pytest.raises(RuntimeError, match="failed to start: ValueError: fake cell: unknown camera"):
        runner.evaluate(AgentSpec("agent", agent=FakeCellOracleAgent()))


def test_bad_exemplar_and_agent_are_one_clear_error(tmp_path):
    from diffusion_policy.env_runner.sim_runner import SimRunner

    runner = SimRunner(exemplars=["chi_9"], n_episodes_per_exemplar=1, progress=False)
    with pytest.raises(ValueError, match="chi_9"):
        runner.evaluate("scripted")
    with pytest.raises(ValueError, match="unknown scripted expert style 'wild'"):
        runner.agent_spec("scripted:wild")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        runner.agent_spec(str(tmp_path / "missing.ckpt"))
    bad_cell = SimRunner(cell={"image_hw": [4, 4]}, n_episodes_per_exemplar=1, progress=False)
    with pytest.raises(ValueError, match="image_hw"):
        bad_cell.evaluate("scripted")


# ----------------------------------------------------------------------------------------------
# The real simulated cell: demo generation and eval_sim.py (tiny runs)
# ----------------------------------------------------------------------------------------------

def test_generate_sim_demos_real_cell_store_loads(tmp_path, capsys):
    from diffusion_policy.env.sim_protocol import CELL_VERSION, first_seed
    from diffusion_policy.scripts.generate_sim_demos import SEED_BLOCK, main

    store = tmp_path / "demos.zarr"
    common = ["-o", str(store), "--workers", "1", "--cameras", "eye_in_hand_rgb",
              "--image-size", "32", "--no-progress"]
    assert main(["--n", "2", "--exemplars", "chi_1,chi_2"] + common) == 0
    out = capsys.readouterr().out
    assert "wrote 2 demos" in out and "chi_1" in out and "demos/min" in out

    rb = ReplayBuffer.create_from_path(store, mode="r")
    assert rb.n_episodes == 2
    expect = {"action": (np.float32, (5,)), "eye_in_hand_rgb": (np.uint8, (32, 32, 3)),
              "robot_joint_pos": (np.float32, (6,)), "robot_eef_pos": (np.float32, (3,)),
              "jaw_state": (np.float32, (2,)), "timestamp": (np.float64, ())}
    for key, (dtype, shape) in expect.items():
        assert rb[key].dtype == dtype and rb[key].shape[1:] == shape, key
    assert any(k.startswith("oracle_") for k in rb.keys())
    assert "left_rgb" not in rb.keys()
    for i, ex in enumerate(["chi_1", "chi_2"]):
        m = rb.episode_meta(i)
        assert (m["exemplar"], m["seed"], m["success"]) == (ex, i * SEED_BLOCK, True)
        assert m["attempts"] >= 1 and "start_time" in m
        assert m["cell_version"] == CELL_VERSION
        ep = rb.get_episode(i)
        a = ep["action"]
        assert set(np.unique(a[:, 3:])) <= {0.0, 1.0}
        # a demo is the pick phase up to the stable grasp: it ends with 3 both-closed commands
        assert np.all(a[-3:, 3:] == 1.0) and not np.all(a[-4, 3:] == 1.0)
        assert len(a) == m["n_pick_steps"]
        np.testing.assert_allclose(np.diff(ep["timestamp"]), 0.1, atol=1e-6)
        assert ep["jaw_state"][0].tolist() == [0.0, 0.0]

    sampler = SequenceSampler(rb, sequence_length=16, pad_before=1, pad_after=7,
                              keys=["eye_in_hand_rgb", "robot_joint_pos", "jaw_state", "action"],
                              key_first_k={"eye_in_hand_rgb": 2, "robot_joint_pos": 2,
                                           "jaw_state": 2})
    assert len(sampler) > 0
    s = sampler.sample_sequence(len(sampler) - 1)
    assert s["eye_in_hand_rgb"].shape == (2, 32, 32, 3) and s["action"].shape == (16, 5)

    # appending continues the store: chi_1's next demo starts after its last seed
    assert main(["--n", "1", "--exemplars", "chi_1"] + common) == 0
    rb = ReplayBuffer.create_from_path(store, mode="r")
    assert rb.n_episodes == 3 and rb.episode_meta(2)["exemplar"] == "chi_1"
    assert rb.episode_meta(2)["seed"] > rb.episode_meta(0)["seed"]
    # appending other cameras to it is refused before anything runs
    capsys.readouterr()
    assert main(["--n", "1", "-o", str(store), "--cameras", "left_rgb", "--image-size", "32",
                 "--no-progress"]) == 2
    assert "appending needs the same --cameras" in capsys.readouterr().err
    # evaluation seeds are never demos, and one store holds one cell version
    assert main(["--n", "1", "--seed", str(first_seed("dev"))] + common) == 2
    assert "not in the 'demo' seed set" in capsys.readouterr().err
    from diffusion_policy.common.replay_buffer import ReplayBuffer as RB

    old = RB.create_from_path(tmp_path / "v1.zarr", mode="a")
    old.add_episode({k: v[:4] for k, v in rb.get_episode(0).items()},
                    {**rb.episode_meta(0), "cell_version": 1})
    assert main(["--n", "1", "-o", str(tmp_path / "v1.zarr")] + common[2:]) == 2
    assert "cell version 1" in capsys.readouterr().err


def test_eval_sim_scripted_real_cell_writes_report(tmp_path):
    out_dir = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "eval_sim.py", "--policy", "scripted", "--n", "1", "--exemplars",
         "chi_1,chi_3", "--workers", "1", "--video", "1", "-o", str(out_dir), "--no-progress",
         "--seeds", "dev", "--randomization", "none"],
        capture_output=True, text=True, cwd=REPO, env={**os.environ, "MUJOCO_GL": "egl"},
        timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Table I" in proc.stdout and "Success Rate" in proc.stdout and "Total" in proc.stdout
    for name in ("results.json", "episodes.csv", "summary.csv", "episodes.jsonl", "table_i.txt",
                 "success_failure.png", "failure_reasons.png", "jaw_timeline.png"):
        assert (out_dir / name).is_file(), name
    res = json.loads((out_dir / "results.json").read_text())
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    meta = res["metadata"]
    assert (meta["seed_set"], meta["seed"], meta["cell_version"]) == ("dev", 100000, CELL_VERSION)
    assert meta["cell"]["randomization"] == "none"
    assert f"simulated cell v{CELL_VERSION}" in proc.stdout and "dev seeds" in proc.stdout
    # the scripted expert picks and hangs both birds of these seeds (first dev seed of each)
    assert [(e["exemplar"], e["seed"], e["success"], e["failure_reason"])
            for e in res["episodes"]] == [("chi_1", 100000, True, None), ("chi_3", 100000, True, None)]
    # where the pads closed on the worse-held hock: the operator's 1.5-4 mm above its centre
    # (these birds' hocks lie level), or less where the other hock lay higher
    assert all(-15.0 < e["pads_above_hock_mm"] <= 4.5 for e in res["episodes"]), res["episodes"]
    total = [s for s in res["summary"] if s["exemplar"] == "Total"][0]
    assert (total["successful"], total["failed"], total["total"]) == (2, 0, 2)
    assert total["success_rate"] == 1.0 and "no failed episodes" in proc.stdout
    videos = sorted((out_dir / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["chi_1_ep000_seed100000.mp4", "chi_3_ep000_seed100000.mp4"]
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(videos[0]))
    frame = reader.get_data(0)
    assert frame.shape == (240, 320, 3) and reader.count_frames() > 10
    reader.close()
    record = json.loads((out_dir / "episodes.jsonl").read_text().splitlines()[0])
    assert record["commanded_jaws"] and record["applied_jaws"] and "info" in record


def test_cli_bad_input_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "eval_sim.py", "--policy", "dance"], capture_output=True,
                       text=True, cwd=REPO)
    assert r.returncode == 2 and "--policy 'dance'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "diffusion_policy.scripts.generate_sim_demos",
                        "--cameras", "top_rgb", "-o", str(tmp_path / "x.zarr")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "unknown camera(s) ['top_rgb']" in r.stderr
    assert not (tmp_path / "x.zarr").exists()
    for cmd in (["eval_sim.py"], ["-m", "diffusion_policy.scripts.generate_sim_demos"]):
        h = subprocess.run([sys.executable, *cmd, "--help"], capture_output=True, text=True,
                           cwd=REPO)
        assert h.returncode == 0 and "usage" in h.stdout


def tiny_checkpoint(path, shape_meta, provenance="current", **policy_kw):
    """A real (tiny, untrained) diffusion-policy checkpoint as train.py writes it (trained, its
    provenance says, on demos from this simulated cell version unless told otherwise)."""
    from diffusion_policy.env.sim_protocol import CELL_VERSION
    from diffusion_policy.common.checkpoint import save_checkpoint
    from diffusion_policy.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
    from diffusion_policy.policy.diffusion_unet import DiffusionUnetPolicy

    policy_cfg = dict(_target_="diffusion_policy.policy.diffusion_unet.DiffusionUnetPolicy",
                      shape_meta=shape_meta, horizon=8, n_obs_steps=2, n_action_steps=4,
                      num_inference_steps=2, down_dims=[16, 32], diffusion_step_embed_dim=16,
                      crop_shape=None, **policy_kw)
    policy = DiffusionUnetPolicy(**{k: v for k, v in policy_cfg.items() if k != "_target_"})
    g = torch.Generator().manual_seed(0)
    data = {k: torch.randn(64, v["shape"][0], generator=g) * 0.1 + 0.5
            for k, v in shape_meta["obs"].items() if v["type"] == "low_dim"}
    data["action"] = torch.cat([torch.rand(64, 3, generator=g), torch.randint(0, 2, (64, 2),
                                                                              generator=g)], 1)
    normalizer = LinearNormalizer()
    normalizer.fit(data, fixed_ranges={"action": {3: (0, 1), 4: (0, 1)}})
    for k, v in shape_meta["obs"].items():
        if v["type"] == "rgb":
            normalizer[k] = SingleFieldLinearNormalizer.create_image()
    policy.set_normalizer(normalizer)
    if provenance == "current":
        provenance = {"cell_version": CELL_VERSION}
    ckpt = save_checkpoint(path, model_state=policy.state_dict(),
                           config={"policy": policy_cfg, "n_obs_steps": 2}, provenance=provenance)
    return ckpt, policy


def test_eval_sim_checkpoint_loads_in_workers(tmp_path):
    """A checkpoint through eval_sim.py --checkpoint, on the kinematic fake so the untrained
    policy's timeouts stay short; then a live Policy object shipped to two workers."""
    shape_meta = {"obs": {"robot_eef_pos": {"shape": [3], "type": "low_dim"},
                          "jaw_state": {"shape": [2], "type": "low_dim"},
                          "oracle_left_leg_pos": {"shape": [3], "type": "low_dim"},
                          "oracle_right_leg_pos": {"shape": [3], "type": "low_dim"}},
                  "action": {"shape": [5]}}
    ckpt, policy = tiny_checkpoint(tmp_path / "tiny.ckpt", shape_meta)
    out_dir = tmp_path / "eval"
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests")}
    proc = subprocess.run(
        [sys.executable, "eval_sim.py", "--checkpoint", str(ckpt), "--n", "2", "--exemplars",
         "chi_1", "--workers", "1", "--max-pick-time", "1.0", "--device", "cpu",
         "--cell-factory", FAKE_FACTORY, "-o", str(out_dir), "--no-progress"],
        capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "tiny" in proc.stdout and "chi_1" in proc.stdout
    res = json.loads((out_dir / "results.json").read_text())
    assert [e["method"] for e in res["episodes"]] == ["tiny", "tiny"]
    assert res["metadata"]["cell"]["cameras"] == []  # a low-dim policy renders no camera
    assert res["metadata"]["trained_on_cell_version"] == res["metadata"]["cell_version"]
    for e in res["episodes"]:
        assert e["n_pick_steps"] >= 1 and (e["success"] or e["failure_reason"])
    # trained on another cell version (here: a file from before versions were kept) is refused
    # with one line, and evaluated with a warning when asked
    old, _ = tiny_checkpoint(tmp_path / "old.ckpt", shape_meta, provenance=None)
    cmd = [sys.executable, "eval_sim.py", "--checkpoint", str(old), "--n", "1", "--exemplars", "chi_1",
           "--workers", "1", "--max-pick-time", "0.5", "--device", "cpu", "--cell-factory", FAKE_FACTORY,
           "-o", str(tmp_path / "old_eval"), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert proc.returncode == 2 and "cell version 1" in proc.stderr and "--allow-cell-version-mismatch" in proc.stderr
    proc = subprocess.run(cmd + ["--allow-cell-version-mismatch"], capture_output=True, text=True, cwd=REPO,
                          env=env, timeout=300)
    assert proc.returncode == 0 and "evaluating anyway" in proc.stderr, proc.stderr[-1000:]
    # the in-training path: a live Policy object shipped to two worker processes
    from diffusion_policy.env_runner.sim_runner import SimRunner

    runner = SimRunner(cell={}, exemplars=["chi_1", "chi_2"], n_episodes_per_exemplar=1,
                       n_workers=2, cell_factory=FAKE_FACTORY, progress=False,
                       shape_meta=shape_meta, n_obs_steps=2, controller={"max_pick_time_s": 0.5})
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    metrics = runner.run(policy)
    # 5 pick steps of at most 6 cm cannot bring the TCP from home down to the legs (~0.5 m):
    # the untrained policy fails both episodes, and every failure is counted under its reason
    assert metrics["dev/n_episodes"] == 2 and metrics["dev/success_rate"] == 0.0
    assert sum(v for k, v in metrics.items() if k.startswith("dev/failures/")) == 2
    assert set(metrics) >= {"dev/success_rate/chi_1", "dev/success_rate/chi_2",
                            "dev/mean_pick_time_s"}
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


def test_policy_overrides_reach_the_loaded_policy(tmp_path):
    """eval_sim --set KEY=VALUE: the checkpoint's policy is rebuilt with the override (checked
    on the chunk the agent returns); an unknown key is one line and exit code 2."""
    from diffusion_policy.env_runner.sim_runner import AgentSpec, SimRunner, build_agent

    shape_meta = {"obs": {"robot_eef_pos": {"shape": [3], "type": "low_dim"},
                          "jaw_state": {"shape": [2], "type": "low_dim"}},
                  "action": {"shape": [5]}}
    ckpt, _ = tiny_checkpoint(tmp_path / "tiny.ckpt", shape_meta)
    obs = {"robot_eef_pos": np.full((2, 3), 0.5, np.float32), "jaw_state": np.zeros((2, 2), np.float32)}
    runner = SimRunner(cell={}, exemplars=["chi_1"], cell_factory=FAKE_FACTORY, progress=False)
    for n in (None, 2):
        spec = runner.agent_spec(str(ckpt), policy_overrides=None if n is None else {"n_action_steps": n})
        agent = build_agent(spec)
        assert agent.act(obs).shape == ((4 if n is None else 2), 5)
    with pytest.raises(ValueError, match="n_action_step.*not keys of the saved policy config"):
        runner.agent_spec(str(ckpt), policy_overrides={"n_action_step": 2})
    with pytest.raises(ValueError, match="checkpoints only"):
        runner.agent_spec("scripted", policy_overrides={"n_action_steps": 2})
    proc = subprocess.run([sys.executable, "eval_sim.py", "--checkpoint", str(ckpt), "--n", "1",
                           "--set", "n_action_step=2", "-o", str(tmp_path / "e")],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2 and "n_action_step" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_override_may_name_a_policy_argument_the_checkpoint_predates():
    """A setting added after a checkpoint was written (absent from its saved config) can still be
    set at load, because it is a constructor argument of the saved _target_; a typo cannot."""
    from diffusion_policy.common.checkpoint import check_policy_overrides

    saved = {"_target_": "diffusion_policy.policy.diffusion_unet.DiffusionUnetPolicy", "horizon": 16,
             "scheduler": {"steps": 8}}
    check_policy_overrides("old.ckpt", saved, {"clip_sample_range": 1.2, "horizon": 8, "scheduler.steps": 4})
    with pytest.raises(KeyError, match=r"clip_sample_rang'\] are not keys of the saved policy config in old.ckpt"):
        check_policy_overrides("old.ckpt", saved, {"clip_sample_rang": 1.2})
    with pytest.raises(KeyError, match="not keys"):  # no importable target: saved keys only
        check_policy_overrides("old.ckpt", {"_target_": "no.such.Policy", "horizon": 16}, {"clip_sample_range": 1})


def test_ctrl_c_is_held_until_the_episode_is_reported_and_logged():
    """Ctrl-C during the report-and-log block lands right after it, never inside, also when
    another thread (numpy's BLAS workers, say) is the one the kernel hands the signal to."""
    import signal
    import threading
    import time

    from diffusion_policy.env_runner.sim_runner import _sigint_deferred

    before = signal.getsignal(signal.SIGINT)
    stop = threading.Event()
    bystander = threading.Thread(target=stop.wait)  # does not block SIGINT
    bystander.start()
    steps = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with _sigint_deferred():
                steps.append("reported")
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(50):  # ample time for the signal to arrive
                    time.sleep(0.002)
                steps.append("logged")
        assert steps == ["reported", "logged"]
        assert signal.getsignal(signal.SIGINT) is before
    finally:
        stop.set()
        bystander.join()


def test_eval_sim_ctrl_c_keeps_finished_episodes(tmp_path, reap_process_group):
    import signal
    import time

    out_dir = tmp_path / "eval"
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests")}
    proc = subprocess.Popen(
        [sys.executable, "eval_sim.py", "--policy", "scripted", "--n", "2000", "--exemplars",
         "chi_1", "--workers", "1", "--cell-factory", FAKE_FACTORY, "-o", str(out_dir),
         "--no-progress"], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True)
    reap_process_group(proc)
    log = out_dir / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.exists() or log.stat().st_size == 0):
        time.sleep(0.2)
    assert log.exists(), "no episode was logged"
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    logged = eval_report.read_jsonl(log)
    res = json.loads((out_dir / "results.json").read_text())
    assert res["metadata"]["interrupted"] is True
    assert 1 <= len(res["episodes"]) == len(logged) < 2000
    assert "interrupted" in stdout and "Table I" in stdout


def test_generate_sim_demos_ctrl_c_keeps_written_demos(tmp_path, reap_process_group):
    import signal
    import time

    store = tmp_path / "demos.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "diffusion_policy.scripts.generate_sim_demos", "--n", "3000",
         "--exemplars", "chi_1,chi_2", "--workers", "1", "--cameras", "eye_in_hand_rgb",
         "--image-size", "16", "--cell-factory", FAKE_FACTORY, "-o", str(store),
         "--no-progress"], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True)
    reap_process_group(proc)
    deadline, n = time.monotonic() + 120, 0
    while time.monotonic() < deadline and n < 2:
        time.sleep(0.3)
        try:
            n = ReplayBuffer.create_from_path(store, mode="r").n_episodes
        except Exception:  # noqa: BLE001 - not created yet
            n = 0
    assert n >= 2, "no demo was written"
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    assert "interrupted: wrote" in stdout
    rb = ReplayBuffer.create_from_path(store, mode="r")
    assert 2 <= rb.n_episodes < 3000
    assert [m["exemplar"] for m in rb.episodes_meta] == ["chi_1"] * rb.n_episodes
    seeds = [m["seed"] for m in rb.episodes_meta]
    assert seeds == sorted(seeds)


def test_eval_sim_image_checkpoint_on_the_real_cell(tmp_path):
    """An image policy on the real cell: cameras follow shape_meta, and loading the policy
    stack around MuJoCo's EGL context does not crash (triton import order)."""
    shape_meta = {"obs": {"eye_in_hand_rgb": {"shape": [3, 32, 32], "type": "rgb"},
                          "robot_joint_pos": {"shape": [6], "type": "low_dim"},
                          "jaw_state": {"shape": [2], "type": "low_dim"}},
                  "action": {"shape": [5]}}
    ckpt, _ = tiny_checkpoint(tmp_path / "img.ckpt", shape_meta, num_keypoints=8,
                              feature_dim=16)
    out_dir = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "eval_sim.py", "--checkpoint", str(ckpt), "--n", "1", "--exemplars",
         "chi_1", "--workers", "1", "--max-pick-time", "0.5", "--device", "cpu", "-o",
         str(out_dir), "--no-progress"],
        capture_output=True, text=True, cwd=REPO, env={**os.environ, "MUJOCO_GL": "egl"},
        timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out_dir / "results.json").read_text())
    assert res["metadata"]["cell"]["cameras"] == ["eye_in_hand_rgb"]
    assert res["metadata"]["cell"]["image_hw"] == [32, 32]
    (episode,) = res["episodes"]
    assert episode["n_pick_steps"] == 5 and episode["failure_reason"] in ("timeout",
                                                                          "unstable_physics")


def test_runner_prepares_its_workers_copies_of_a_policy_and_leaves_the_callers_alone():
    """A policy object handed to SimRunner (training's EMA model) runs in worker processes from a
    copy prepared for inference (oneDNN-packed on a CPU, as a loaded checkpoint is); in this
    process it is the caller's own object, run as the caller prepared it and never changed."""
    from diffusion_policy.accel.packed_conv import num_packed
    from diffusion_policy.env_runner.sim_runner import SimRunner, build_agent
    from diffusion_policy.policy.diffusion_unet import DiffusionUnetPolicy

    meta = {"obs": {"left_rgb": {"shape": [3, 64, 64], "type": "rgb"},
                    "robot_joint_pos": {"shape": [6], "type": "low_dim"}}, "action": {"shape": [5]}}
    policy = DiffusionUnetPolicy(meta, horizon=8, n_obs_steps=2, n_action_steps=4, down_dims=[16, 32],
                                 diffusion_step_embed_dim=16, crop_shape=[56, 56])
    for n_workers, inference, runs in ((2, "auto", "float32"), (2, "plain", "plain"), (1, "auto", None)):
        runner = SimRunner(cell={}, exemplars=["chi_1"], n_workers=n_workers, progress=False, inference=inference,
                           shape_meta=meta, n_obs_steps=2)
        spec = runner._worker_spec(runner.agent_spec(policy), for_processes=n_workers > 1).agent
        agent = build_agent(spec)
        if runs is None:
            assert not spec.copied and agent.policy is policy
            continue
        assert spec.copied and agent.policy is not policy
        assert agent.policy.inference_runs == runs
        assert (num_packed(agent.policy) > 0) == (runs != "plain")
    assert num_packed(policy) == 0 and not hasattr(policy, "inference_runs")
    with pytest.raises(ValueError, match="inference='fp8'"):
        SimRunner(cell={}, inference="fp8")


def test_generate_sim_demos_records_cell_overrides_and_expert_flags_and_keeps_one_recipe(tmp_path, capsys):
    """``--cell`` / ``--expert-speed`` / ``--expert-pace`` reach the cell and the expert, are
    recorded with every demo, and a store refuses a second recipe; training adopts them."""
    from omegaconf import OmegaConf

    from diffusion_policy.dataset.replay_dataset import DatasetConfigError, store_cell_overrides
    from diffusion_policy.scripts.generate_sim_demos import main
    from diffusion_policy.workspace.train_workspace import TrainWorkspace

    store = tmp_path / "fast.zarr"
    common = ["-o", str(store), "--workers", "1", "--cameras", "none", "--no-progress",
              "--exemplars", "chi_1"]
    fast = ["--cell", "rehang.hook_dwell_s=0.2", "--cell", "target_interpolation=linear",
            "--expert-speed", "2", "--expert-pace", "flowing"]
    assert main(["--n", "1"] + common + fast) == 0
    rb = ReplayBuffer.create_from_path(store, mode="r")
    m = rb.episode_meta(0)
    assert m["cell_overrides"] == {"rehang": {"hook_dwell_s": 0.2}, "target_interpolation": "linear"}
    assert m["expert_kwargs"] == {"speed_scale": 2.0, "pace": "flowing"}
    assert store_cell_overrides(rb) == m["cell_overrides"]
    capsys.readouterr()
    assert main(["--n", "1"] + common) == 2  # the default recipe into this store: refused
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "one recipe" in err and "-o" in err
    assert ReplayBuffer.create_from_path(store, mode="r").n_episodes == 1
    assert main(["--n", "1"] + common[:2] + ["--cameras", "none", "--no-progress", "--cell",
                                               "rehang.hook_dwel_s=0.2", "-o", str(tmp_path / "x.zarr")]) == 2
    assert "hook_dwel_s" in capsys.readouterr().err

    class _Buffer:  # two episodes that disagree
        episodes_meta = [{"source": "sim_scripted_expert", "cell_overrides": {"max_step_m": 0.1}},
                         {"source": "sim_scripted_expert"}]

    with pytest.raises(DatasetConfigError, match="one store holds one cell"):
        store_cell_overrides(_Buffer(), "mixed.zarr")

    class _Workspace:  # what adopt_cell_overrides reads of a workspace
        cfg = OmegaConf.create({"task": {"env_runner": {"cell": {"image_hw": [96, 96],
                                                                 "rehang": {"hook_dwell_s": 0.3}}}}})
        printed = []

        def print(self, *a):
            self.printed.append(" ".join(map(str, a)))

    ws = _Workspace()
    TrainWorkspace.adopt_cell_overrides(ws, m["cell_overrides"])
    cell = OmegaConf.to_container(ws.cfg.task.env_runner.cell)
    # recorded keys fill in; the configured rollout cell's own keys win
    assert cell == {"image_hw": [96, 96], "rehang": {"hook_dwell_s": 0.3},
                    "target_interpolation": "linear"}
    assert ws.printed and "recorded in the store" in ws.printed[0]


def test_git_commit_marks_a_run_from_uncommitted_code(tmp_path):
    from diffusion_policy.scripts.eval_sim import git_commit

    assert git_commit(tmp_path) is None  # not a checkout (e.g. an installed wheel)
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    git = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, env=env, check=True,  # noqa: E731
                                    capture_output=True)
    git("init", "-q")
    (tmp_path / "policy.py").write_text("x = 1\n")
    git("add", "policy.py")
    git("commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD").stdout.decode().strip()
    assert git_commit(tmp_path) == head
    (tmp_path / "outputs.json").write_text("{}")  # untracked run outputs do not count
    assert git_commit(tmp_path) == head
    (tmp_path / "policy.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == head + "-dirty"
