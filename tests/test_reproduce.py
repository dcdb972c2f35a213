"""`make reproduce` / `make reproduce-gpu`: the whole pipeline at a tiny size, resumed, one table."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "WANDB_MODE": "disabled",
       "PY": sys.executable}

# the image side at 32x32 and every network a few channels wide: minutes become seconds
TINY = ["--image-size", "32",
        "--set-train", "task.image_shape=[3,32,32]",
        "--set-train", "task.env_runner.cell.image_hw=[32,32]",
        "--set-train", "policy.crop_shape=[28,28]", "--set-train", "policy.trunk_width=4",
        "--set-train", "policy.num_keypoints=4", "--set-train", "policy.feature_dim=8",
        "--set-train", "diffusion_unet:policy.down_dims=[8,16]",
        "--set-train", "diffusion_unet:policy.diffusion_step_embed_dim=8",
        "--set-train", "diffusion_unet:policy.num_inference_steps=2",
        "--set-train", "ibc_dfo:policy.hidden_dim=16", "--set-train", "ibc_dfo:policy.train_n_neg=8",
        "--set-train", "ibc_dfo:policy.pred_n_samples=16",
        "--set-train", "training.num_epochs=1", "--set-train", "training.lr_warmup_steps=1",
        "--set-train", "dataloader.batch_size=32",
        "--set-train", "val_dataloader.batch_size=32", "--set-train", "dataloader.num_workers=0",
        "--set-train", "val_dataloader.num_workers=0",
        "--set-train", "task.dataset.val_ratio=0.0",
        "--n-demos", "2", "--n-eval", "1", "--heldout", "heldout_1", "--video", "0",
        "--max-pick-time", "1",  # an untrained policy would use its whole budget every episode
        "--methods", "diffusion_unet"]  # every stage once; tabling several methods: test_sim_eval


def test_gpu_script_runs_the_pipeline_on_the_cpu_resumes_and_tables_it(tmp_path):
    """scripts/reproduce_gpu.sh (paper profile; DEVICE=cpu here) end to end at a tiny size:
    demos on the demo seeds -> the image diffusion policy -> test-seed evaluations -> one Table I;
    the second call finds every stage done and only rebuilds the table."""
    out = tmp_path / "run"
    env = {**ENV, "DEVICE": "cpu", "WORKERS": "1", "TRAIN_WALL_S": "600"}
    cmd = ["bash", "scripts/reproduce_gpu.sh", "-o", str(out), *TINY]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    record = json.loads((out / "reproduce.json").read_text())
    stages = record["stages"]
    assert set(stages) == {"demos", "train/diffusion_unet", "eval/diffusion_unet",
                           "eval/diffusion_unet_heldout"}
    assert all(s["runs"][-1]["exit"] == 0 and s["wall_s_total"] > 0 for s in stages.values())
    assert "training.max_wall_s=600" in stages["train/diffusion_unet"]["command"]
    assert "--seeds test" in stages["eval/diffusion_unet"]["command"]
    assert record["cell_version"] >= 2 and record["machine"] and record["profile"] == "paper"
    table = (out / "table" / "table_i.md").read_text()
    heldout = (out / "table_heldout" / "table_i.md").read_text()
    assert "diffusion_unet_image_paper" in table and "diffusion_unet_image_paper" in heldout
    assert all(bird in table for bird in ("chi_1", "chi_2", "chi_3")) and "heldout_1" not in table
    assert "heldout_1" in heldout and "chi_1" not in heldout
    results = json.loads((out / "table" / "results.json").read_text())
    assert len(results["episodes"]) == 3 and results["metadata"]["seed_set"] == "test"
    assert "[train/diffusion_unet] epoch 0 | step" in proc.stdout  # tqdm redraws stay in the log
    assert all(1_000_000 <= e["seed"] < 2_000_000 for e in results["episodes"])
    assert "\r" not in proc.stdout
    assert (out / "table" / "success_failure.png").stat().st_size > 0
    summary = json.loads((out / "train" / "diffusion_unet" / "summary.json").read_text())
    assert summary["epochs"] == 1

    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("skipped:") == 4  # demos, the training, 2 evaluations
    assert json.loads((out / "reproduce.json").read_text())["stages"] == stages


def test_reproduce_cli_help_and_bad_input():
    base = [sys.executable, "-m", "diffusion_policy.scripts.reproduce"]
    proc = subprocess.run([*base, "--help"], cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and "--profile" in proc.stdout and "--stages" in proc.stdout
    for bad, words in ((["--methods", "bc"], "unknown ['bc']"),
                       (["--set-train", "dp:policy.x=1"], "'dp' is not a method"),
                       (["--stages", "demos,deploy"], "unknown ['deploy']")):
        proc = subprocess.run([*base, *bad, "--dry-run"], cwd=REPO, env=ENV, capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr


def test_reproduce_makes_its_demos_under_a_preset(tmp_path):
    """``--preset v2`` reaches the demo stage (cell v2's settings for the README's Table I)."""
    base = [sys.executable, "-m", "diffusion_policy.scripts.reproduce", "-o", str(tmp_path / "r"),
            "--dry-run"]
    proc = subprocess.run([*base, "--preset", "v2"], cwd=REPO, env=ENV, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    demos = [line for line in proc.stdout.splitlines() if "generate_sim_demos" in line]
    assert demos and all("--preset v2" in line for line in demos), proc.stdout
    plain = subprocess.run(base, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
    assert plain.returncode == 0 and "--preset" not in plain.stdout
