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

def test_table_i_reproduces_paper_numbers():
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
