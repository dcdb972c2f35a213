"""Hydra sweeps: the ablation config keeps each policy's settings, the launcher configs compose,
a 2-job submitit-local sweep trains and evaluates in the simulated cell, and the aggregator turns
the runs into a mean ± std table and a plot. The commands are the ones docs/scale_out.md shows.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffusion_policy.scripts import aggregate_runs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_training import COMMON, ENV, REPO, SMALL, make_store  # noqa: E402

CONFIG_DIR = REPO / "config"
POLICIES = ["diffusion_unet", "ibc_dfo", "lstm_gmm"]


def composed(config: str, overrides=(), hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=config, overrides=list(overrides), return_hydra_config=hydra)


@pytest.mark.parametrize("obs", ["lowdim", "image"])
@pytest.mark.parametrize("policy", POLICIES)
def test_sweeping_method_carries_the_policys_own_train_config(policy, obs):
    swept = OmegaConf.to_container(composed("sweep_ablation", [f"method={policy}_{obs}"]))
    direct = OmegaConf.to_container(composed(f"train_{policy}_{obs}"))
    # the only differences: one evaluation at the end, and requeued jobs resume
    assert swept["training"].pop("rollout_every") == "${training.num_epochs}"
    assert swept["training"].pop("resume") is True
    direct["training"].pop("rollout_every"), direct["training"].pop("resume")
    assert swept == direct  # horizon, n_obs_steps, batch size, EMA, policy node: all the policy's


def test_ablation_grid_is_policy_by_demos_by_seed():
    params = composed("sweep_ablation", hydra=True).hydra.sweeper.params
    assert params["method"].split(",") == [f"{p}_lowdim" for p in POLICIES]
    assert params["task.dataset.max_train_episodes"] == "10,25,50"
    assert params["training.seed"] == "0,1,2"


@pytest.mark.parametrize("launcher,target,fields", [
    ("slurm", "SlurmLauncher", {"partition": "gpu", "gpus_per_node": 1, "cpus_per_task": 8,
                                "timeout_min": 1440, "mem_gb": 64, "array_parallelism": 16,
                                "tasks_per_node": 1}),
    ("local_submitit", "LocalLauncher", {"gpus_per_node": 0, "tasks_per_node": 1}),
    ("local_parallel", "JoblibLauncher", {"n_jobs": 2}),
])
def test_launcher_configs_compose(launcher, target, fields):
    cfg = composed("sweep_ablation", [f"hydra/launcher={launcher}"], hydra=True)
    node = cfg.hydra.launcher
    assert node._target_.endswith(target)
    for key, value in fields.items():
        assert node[key] == value, key
    if launcher == "slurm":  # every field is a command-line override away
        node = composed("sweep_ablation", ["hydra/launcher=slurm", "hydra.launcher.partition=a100",
                                           "hydra.launcher.array_parallelism=4"],
                        hydra=True).hydra.launcher
        assert (node.partition, node.array_parallelism) == ("a100", 4)


# --------------------------------------------------------------------------------------------
# a real sweep: 2 submitit-local jobs, each training then evaluating in the simulated cell

TINY_EVAL = ["task.env_runner.exemplars=[chi_1]", "task.env_runner.n_episodes_per_exemplar=1",
             "task.env_runner.n_workers=0", "task.env_runner.n_videos=0",
             "+task.env_runner.controller={max_pick_time_s:2.0}"]


# ~80 s on 2 cores (two submitit jobs, each training then rolling out in the sim cell): `make
# test-all` only. The default run keeps its parts: the Hydra multirun into per-seed run dirs
# (test_training), the launcher configs composing and the aggregator on its own (below).
@pytest.mark.slow
def test_submitit_local_sweep_then_aggregate(tmp_path):
    # every sweep run ends with a rollout evaluation in the simulated cell: the task's env_runner
    runner = composed("sweep_ablation").task.get("env_runner")
    assert runner is not None and runner._target_.endswith(".SimRunner"), runner
    store = make_store(tmp_path / "lowdim.zarr", image=False)
    sweep_dir = tmp_path / "sweep"
    # COMMON turns rollouts off for the training tests; the sweep's own end-of-run rollout is
    # what this test exercises, so drop that override
    common = [o for o in COMMON if not o.startswith("training.rollout_every=")]
    cmd = [sys.executable, "train.py", "-m", "--config-name=sweep_ablation",
           "hydra/launcher=local_submitit", "method=lstm_gmm_lowdim",
           "task.dataset.max_train_episodes=4", "training.seed=0,1",
           f"hydra.sweep.dir={sweep_dir}", f"task.dataset_path={store}", *common,
           *SMALL["lstm_gmm"], "training.num_epochs=1", "training.max_train_steps=2",
           *TINY_EVAL]
    proc = subprocess.run(cmd, cwd=REPO, env={**ENV, "MUJOCO_GL": "egl"}, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]

    runs = sorted(p.parent for p in sweep_dir.glob("*/summary.json"))
    assert [p.name for p in runs] == ["0", "1"]
    seeds, rates, val_losses = [], [], []
    for run in runs:
        cfg = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
        assert cfg["horizon"] == 10 and cfg["dataloader"]["batch_size"] == 16
        assert cfg["task"]["dataset"]["max_train_episodes"] == 4
        last = json.loads((run / "summary.json").read_text())["last_metrics"]
        seeds.append(cfg["training"]["seed"])
        assert last["dev/n_episodes"] == 1  # the run ended with its rollout evaluation
        assert last["dev/success_rate"] in (0.0, 1.0)  # the rate of that one episode
        rates.append(last["dev/success_rate"])
        val_losses.append(last["val_loss"])
    assert sorted(seeds) == [0, 1]

    for metric, values in [("dev/success_rate", rates), ("val_loss", val_losses)]:
        args = [sys.executable, "-m", "diffusion_policy.scripts.aggregate_runs", str(sweep_dir)]
        if metric != aggregate_runs.DEFAULT_METRIC:
            args += ["--metric", metric]
        out = subprocess.run(args, cwd=REPO, env=ENV, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        assert "lstm_gmm_lowdim" in out.stdout and "2 of 2 finished runs" in out.stdout
        slug = metric.replace("/", "_")
        rows = list(csv.DictReader(open(sweep_dir / f"ablation_{slug}.csv")))
        assert len(rows) == 1 and rows[0]["n_demos"] == "4" and rows[0]["n_seeds"] == "2"
        assert float(rows[0]["mean"]) == pytest.approx(np.mean(values))
        assert float(rows[0]["std"]) == pytest.approx(np.std(values, ddof=1))
        assert (sweep_dir / f"ablation_{slug}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------------------------
# the aggregator on its own: grouping, statistics, unfinished runs, an unknown metric

def write_run(root: Path, num: int, name: str, n_demos, seed: int, metrics: dict | None):
    run = root / str(num)
    (run / ".hydra").mkdir(parents=True)
    cfg = {"name": name, "training": {"seed": seed},
           "task": {"dataset": {"max_train_episodes": n_demos}}}
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    if metrics is not None:
        (run / "summary.json").write_text(json.dumps({"last_metrics": metrics}))


def test_aggregate_groups_by_policy_and_demos(tmp_path, capsys):
    values = {}
    num = 0
    for name in ("train_lstm_gmm_lowdim", "train_diffusion_unet_lowdim"):
        for n_demos in (25, 10, None):
            for seed in (2, 0, 1):
                v = 0.1 * seed + (n_demos or 100) / 100 + (name == "train_diffusion_unet_lowdim")
                values.setdefault((name, n_demos), []).append(v)
                write_run(tmp_path, num, name, n_demos, seed, {"dev/success_rate": v})
                num += 1
    write_run(tmp_path, num, "train_ibc_dfo_lowdim", 10, 0, None)  # still running
    write_run(tmp_path, num + 1, "train_ibc_dfo_lowdim", 10, 1, {"val_loss": 1.0})  # no rollout

    assert aggregate_runs.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "18 of 19 finished runs aggregated; 1 without dev/success_rate; 1 unfinished" in out
    rows = list(csv.DictReader(open(tmp_path / "ablation_dev_success_rate.csv")))
    assert [(r["policy"], r["n_demos"]) for r in rows] == [
        ("diffusion_unet_lowdim", "10"), ("diffusion_unet_lowdim", "25"),
        ("diffusion_unet_lowdim", "all"), ("lstm_gmm_lowdim", "10"), ("lstm_gmm_lowdim", "25"),
        ("lstm_gmm_lowdim", "all")]
    for r in rows:
        name = "train_" + r["policy"]
        v = values[(name, None if r["n_demos"] == "all" else int(r["n_demos"]))]
        assert r["seeds"] == "0 1 2" and r["n_seeds"] == "3"
        assert float(r["mean"]) == pytest.approx(np.mean(v))
        assert float(r["std"]) == pytest.approx(np.std(v, ddof=1))

    assert aggregate_runs.main([str(tmp_path), "--metric", "dev/succes_rate"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dev/succes_rate" in err[0] and "dev/success_rate" in err[0]
    assert aggregate_runs.main([str(tmp_path / "nowhere")]) == 2
