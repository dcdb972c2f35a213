"""Training: train.py end to end per policy, safe checkpoints, exact resume, clear config errors.

Every run trains small models for a few steps on a synthetic store written with the real
replay buffer; train.py runs as a subprocess exactly as a user runs it.
"""
from __future__ import annotations

import copy
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from diffusion_policy.common.checkpoint import (CheckpointError, flatten_state, load_policy,
                                                read_checkpoint, save_checkpoint,
                                                unflatten_state)
from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.workspace.train_workspace import (TopKCheckpoints, TrainingConfigError,
                                                       use_fused_adamw)

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "config"
ENV = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "HYDRA_FULL_ERROR": "0", "PYTHONPATH": str(REPO)}

IMAGE_HW = 20
N_EPISODES, EPISODE_LEN = 6, 24

# Small-model overrides per policy group; every run also gets COMMON.
SMALL = {
    "diffusion_unet": ["policy.down_dims=[16,32]", "policy.diffusion_step_embed_dim=16",
                       "policy.num_inference_steps=4"],
    "ibc_dfo": ["policy.hidden_dim=32", "policy.train_n_neg=32", "policy.pred_n_samples=64"],
    "lstm_gmm": ["policy.rnn_hidden_dim=16"],
}
IMAGE_SMALL = [f"task.image_shape=[3,{IMAGE_HW},{IMAGE_HW}]", "policy.crop_shape=[16,16]",
               "policy.share_rgb_model=true", "training.max_train_steps=2",
               "training.max_val_steps=1", "dataloader.batch_size=8", "val_dataloader.batch_size=8"]
COMMON = ["dataloader.batch_size=16", "val_dataloader.batch_size=16", "dataloader.num_workers=0",
          "val_dataloader.num_workers=0", "task.dataset.val_ratio=0.2", "training.lr_warmup_steps=2",
          "training.checkpoint_every=1", "training.progress=false", "training.rollout_every=0"]


def make_store(path: Path, image: bool, cell_version: int | None = None,
               first_cell_version: int | None = None) -> Path:
    """Demonstrations with learnable structure: move to a goal, then close the jaws (recorded,
    their meta says, on this simulated cell version unless told otherwise)."""
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    cell_version = CELL_VERSION if cell_version is None else cell_version
    first_cell_version = cell_version if first_cell_version is None else first_cell_version
    rb = ReplayBuffer.create_empty_zarr(path, overwrite=True)
    rng = np.random.default_rng(0)
    for e in range(N_EPISODES):
        t = np.linspace(0.0, 1.0, EPISODE_LEN, dtype=np.float32)[:, None]
        goal = rng.uniform(-0.2, 0.2, 3).astype(np.float32)
        pos = 0.5 + goal[None] * t
        jaws = np.concatenate([t > 0.6, t > 0.7], axis=1).astype(np.float32)
        data = {"action": np.concatenate([pos, jaws], axis=1),
                "robot_joint_pos": np.concatenate([pos, -pos], axis=1),
                "robot_eef_pos": pos, "jaw_state": jaws,
                "oracle_left_leg_pos": np.repeat(goal[None], EPISODE_LEN, 0),
                "oracle_right_leg_pos": np.repeat(-goal[None], EPISODE_LEN, 0)}
        data["oracle_left_leg_from_tcp"] = data["oracle_left_leg_pos"] - pos
        data["oracle_right_leg_from_tcp"] = data["oracle_right_leg_pos"] - pos
        if image:
            for key in ("eye_in_hand_rgb", "left_rgb", "right_rgb"):
                data[key] = rng.integers(0, 255, (EPISODE_LEN, IMAGE_HW, IMAGE_HW, 3), np.uint8)
        rb.add_episode({k: np.ascontiguousarray(v) for k, v in data.items()},
                       meta={"exemplar": e % 3, "success": True, "source": "sim_scripted_expert",
                             "cell_version": cell_version if e else first_cell_version})
    return path


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    return {"lowdim": make_store(root / "lowdim.zarr", image=False),
            "image": make_store(root / "image.zarr", image=True)}




def train(config: str, store: Path, run_dir: Path, *extra: str, check: bool = True,
          timeout: float = 240) -> subprocess.CompletedProcess:
    group = config.removeprefix("train_").rsplit("_", 1)[0]
    overrides = [f"task.dataset_path={store}", f"hydra.run.dir={run_dir}", *COMMON,
                 *SMALL.get(group, []), *(IMAGE_SMALL if config.endswith("_image") else []),
                 *extra]
    proc = subprocess.run([sys.executable, "train.py", f"--config-name={config}", *overrides],
                          cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"train.py failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-5000:]}")
    return proc


def read_log(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "logs.jsonl").read_text().splitlines()]


def step_records(run_dir: Path) -> list[dict]:
    return [r for r in read_log(run_dir) if not r.get("epoch_end")]


def lowdim_obs(batch: int = 3, n_obs_steps: int = 2) -> dict:
    g = torch.Generator().manual_seed(1)
    return {"robot_joint_pos": 0.5 + 0.1 * torch.randn(batch, n_obs_steps, 6, generator=g),
            "robot_eef_pos": 0.5 + 0.1 * torch.randn(batch, n_obs_steps, 3, generator=g),
            "jaw_state": torch.zeros(batch, n_obs_steps, 2),
            "oracle_left_leg_pos": 0.1 * torch.randn(batch, n_obs_steps, 3, generator=g),
            "oracle_right_leg_pos": 0.1 * torch.randn(batch, n_obs_steps, 3, generator=g),
            "oracle_left_leg_from_tcp": 0.1 * torch.randn(batch, n_obs_steps, 3, generator=g),
            "oracle_right_leg_from_tcp": 0.1 * torch.randn(batch, n_obs_steps, 3, generator=g)}


# --------------------------------------------------------------------------------------------
# train.py end to end, one run per policy

CONFIGS = [("train_diffusion_unet_lowdim", "lowdim"), ("train_ibc_dfo_lowdim", "lowdim"),
           ("train_lstm_gmm_lowdim", "lowdim"), ("train_diffusion_unet_image", "image")]


@pytest.mark.parametrize("config,kind", CONFIGS)
def test_train_py_trains_and_checkpoint_loads(config, kind, stores, tmp_path):
    run_dir = tmp_path / "run"
    proc = train(config, stores[kind], run_dir, "training.num_epochs=2")
    assert "training summary" in proc.stdout
    steps = step_records(run_dir)
    assert [r["global_step"] for r in steps] == list(range(1, len(steps) + 1)) and len(steps) >= 4
    assert all(np.isfinite(r["train_loss"]) for r in steps)
    epochs = [r for r in read_log(run_dir) if r.get("epoch_end")]
    assert [r["epoch"] for r in epochs] == [0, 1] and "val_loss" in epochs[-1]
    assert "val_action_mse" in epochs[-1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["global_step"] == len(steps) and summary["epochs"] == 2
    assert not Path(summary["best_checkpoint"]).is_absolute()  # the run folder can be moved
    assert (run_dir / summary["best_checkpoint"]).exists()
    assert (run_dir / ".hydra" / "config.yaml").exists()
    assert "training curves:" in proc.stdout
    assert (run_dir / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Training report" in (run_dir / "report.html").read_text()

    policy = load_policy(run_dir / "checkpoints" / "latest.ckpt", "cpu")
    assert not policy.training
    if kind == "lowdim":
        obs = lowdim_obs()
    else:
        obs = {**{k: v for k, v in lowdim_obs().items()
                  if k in ("robot_joint_pos", "jaw_state")},
               **{k: torch.rand(3, 2, 3, IMAGE_HW, IMAGE_HW)
                  for k in ("eye_in_hand_rgb", "left_rgb", "right_rgb")}}
    with torch.inference_mode():
        out = policy.predict_action(obs)
    assert out["action"].shape[0] == 3 and out["action"].shape[-1] == 5
    assert set(torch.unique(out["action"][..., 3:]).tolist()) <= {0.0, 1.0}


def test_training_report_reads_rollouts_and_draws_the_summary(tmp_path, capsys):
    from diffusion_policy.workspace.training_report import main, read_training_log, rollout_rows

    run = tmp_path / "run"
    (run / "rollouts" / "run_0000" / "videos").mkdir(parents=True)
    video = run / "rollouts" / "run_0000" / "videos" / "chi_1_ep000_seed100000.mp4"
    lines = []
    for epoch in range(4):
        lines += [{"global_step": 3 * epoch + k, "epoch": epoch, "train_loss": 1.0 / (1 + epoch + k)}
                  for k in range(1, 4)]
        end = {"epoch": epoch, "train_loss": 0.5 / (1 + epoch), "global_step": 3 * epoch + 3,
               "epoch_end": True, "val_loss": 0.4 / (1 + epoch), "val_action_mse": 0.2 / (1 + epoch)}
        if epoch in (1, 3):
            end.update({"dev/success_rate": 0.25 * epoch, "dev/success_rate/chi_1": 0.5,
                        "dev/n_episodes": 4, "dev/failures/missed_leg": 4 - epoch,
                        "dev/video": str(video)})
        lines.append(end)
    (run / "logs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"torn": ')
    steps, epochs = read_training_log(run)
    assert len(steps) == 12 and [r["epoch"] for r in epochs] == [0, 1, 2, 3]
    rows = rollout_rows(epochs, run)
    assert [(r["epoch"], r["success_rate"]) for r in rows] == [(1, 0.25), (3, 0.75)]
    assert rows[0]["failures"] == {"missed_leg": 3} and rows[0]["per_exemplar"] == {"chi_1": 0.5}
    assert rows[0]["video"] == "rollouts/run_0000/videos/chi_1_ep000_seed100000.mp4"
    video.write_bytes(b"\x00")  # only a file that exists is linked
    assert main([str(run)]) == 0
    png = (run / "summary.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    page = (run / "report.html").read_text()
    assert page.count("<video") == 2 and 'src="rollouts/run_0000/videos/chi_1_ep000_seed100000.mp4"' in page
    assert "75.0 %" in page and "missed_leg 1" in page and "data:image/png;base64," in page
    assert "Rollouts during training (dev seeds)" in page
    assert main([str(tmp_path / "nowhere")]) == 2
    assert "no training log" in capsys.readouterr().err


def test_training_report_reads_old_logs_whose_dev_rollouts_were_named_test(tmp_path):
    """Runs logged before the metrics were named after their seed set wrote test/... for dev-seed
    rollouts: their reports still read, and say the seeds the run's config ran them on."""
    from diffusion_policy.workspace.training_report import render_training_html, rollout_rows

    run = tmp_path / "old_run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(
        yaml.safe_dump({"task": {"env_runner": {"seed_set": "dev"}}}))
    end = {"epoch": 0, "global_step": 3, "epoch_end": True, "train_loss": 0.5,
           "test/success_rate": 0.5, "test/success_rate/chi_2": 0.25, "test/n_episodes": 8,
           "test/failures/one_leg_only": 4}
    (run / "logs.jsonl").write_text(json.dumps(end) + "\n")
    rows = rollout_rows([end], run)
    assert rows == [dict(epoch=0, seed_set="test", success_rate=0.5, n_episodes=8,
                         per_exemplar={"chi_2": 0.25}, failures={"one_leg_only": 4}, video=None)]
    page = render_training_html(run)
    assert "Rollouts during training (dev seeds)" in page and "50.0 %" in page


def test_multirun_sweeps_seeds_into_separate_run_dirs(stores, tmp_path):
    sweep = tmp_path / "sweep"
    overrides = [f"task.dataset_path={stores['lowdim']}", f"hydra.sweep.dir={sweep}", *COMMON,
                 *SMALL["diffusion_unet"], "training.num_epochs=1", "training.max_train_steps=2",
                 "training.seed=0,1"]
    proc = subprocess.run([sys.executable, "train.py", "-m",
                           "--config-name=train_diffusion_unet_lowdim", *overrides],
                          cwd=REPO, env=ENV, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seeds = []
    for job in ("0", "1"):
        ckpt = read_checkpoint(sweep / job / "checkpoints" / "latest.ckpt")
        seeds.append(ckpt.config["training"]["seed"])
        assert ckpt.state["global_step"] == 2
    assert seeds == [0, 1]


def test_every_frame_is_the_current_observation_of_some_window(stores):
    """Episodes end at the hand-over to the rehang: their last frames (second jaw closing, both
    held) must reach training as observations, with the final action repeated past the end."""
    from diffusion_policy.dataset.replay_dataset import ReplayDataset

    meta = {"obs": {"robot_eef_pos": {"shape": [3], "type": "low_dim"},
                    "jaw_state": {"shape": [2], "type": "low_dim"}}, "action": {"shape": [5]}}
    rb = ReplayBuffer.create_from_path(stores["lowdim"], mode="r")
    for horizon, n_obs, n_act in ((16, 2, 8), (10, 10, 1), (2, 2, 1)):
        ds = ReplayDataset(stores["lowdim"], meta, horizon=horizon, n_obs_steps=n_obs,
                           n_action_steps=n_act)
        assert ds.pad_after == max(n_act - 1, horizon - n_obs)
        seen = {tuple(np.round(ds[i]["obs"]["robot_eef_pos"][-1].numpy(), 6)) for i in range(len(ds))}
        frames = {tuple(np.round(p, 6)) for p in rb["robot_eef_pos"][:]}
        assert frames <= seen, (horizon, n_obs, len(frames - seen))
        last = ds[len(ds) - 1]  # the final window: its actions past the end repeat the last one
        assert torch.equal(last["action"][-1], torch.as_tensor(rb["action"][-1]))


def test_train_py_help():
    proc = subprocess.run([sys.executable, "train.py", "--help"], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "train_diffusion_unet_image" in proc.stdout


# --------------------------------------------------------------------------------------------
# save -> load, resume

def test_load_policy_predicts_exactly_what_training_ended_with(stores, tmp_path):
    from hydra import compose, initialize_config_dir

    from diffusion_policy.workspace.train_workspace import TrainWorkspace

    run_dir = tmp_path / "run"
    overrides = [f"task.dataset_path={stores['lowdim']}", *COMMON, *SMALL["diffusion_unet"],
                 "training.num_epochs=1", "logging.mode=disabled"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="train_diffusion_unet_lowdim", overrides=overrides)
    ws = TrainWorkspace(cfg, output_dir=run_dir)
    ws.run()
    obs = lowdim_obs()
    trained = ws.eval_policy.eval()
    assert ws.ema is not None and trained is ws.ema.averaged_model
    loaded = load_policy(run_dir / "checkpoints" / "latest.ckpt", "cpu")
    with torch.inference_mode():
        torch.manual_seed(7)
        expected = trained.predict_action(obs)
        torch.manual_seed(7)
        got = loaded.predict_action(obs)
    for key in ("action", "action_pred"):
        assert torch.equal(expected[key], got[key]), key
    # the non-EMA weights and the normalizer ride along too
    ckpt = read_checkpoint(run_dir / "checkpoints" / "latest.ckpt")
    for name, value in ws.model.state_dict().items():
        assert torch.equal(ckpt.model_state[name], value), name
    assert any(k.startswith("normalizer.") for k in ckpt.model_state)
    # what the weights were trained on: the store's simulated cell version
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    assert ckpt.provenance["cell_version"] == CELL_VERSION
    # inference settings are overridable at load time, and a typo is refused
    assert load_policy(ckpt.path, overrides={"num_inference_steps": 2}).num_inference_steps == 2
    with pytest.raises(KeyError, match="num_inference_stepz"):
        load_policy(ckpt.path, overrides={"num_inference_stepz": 2})


def test_num_threads_sets_the_training_process_threads_and_refuses_zero(stores, tmp_path):
    """training.num_threads=1: torch runs the training on one CPU thread (a 2-core machine shared
    with another job); 0 is one clear error naming the key."""
    from hydra import compose, initialize_config_dir

    from diffusion_policy.workspace.train_workspace import TrainingConfigError, TrainWorkspace

    overrides = [f"task.dataset_path={stores['lowdim']}", *COMMON, *SMALL["diffusion_unet"],
                 "training.num_epochs=1", "training.max_train_steps=1", "logging.mode=disabled"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        default = compose(config_name="train_diffusion_unet_lowdim", overrides=overrides)
        one = compose(config_name="train_diffusion_unet_lowdim",
                      overrides=[*overrides, "training.num_threads=1"])
        zero = compose(config_name="train_diffusion_unet_lowdim",
                       overrides=[*overrides, "training.num_threads=0"])
    assert default.training.num_threads is None  # torch's default unless asked
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(TrainingConfigError, match=r"training.num_threads is 0; use a whole"):
            TrainWorkspace(zero, output_dir=tmp_path / "zero").run()
        assert torch.get_num_threads() == 2
        TrainWorkspace(one, output_dir=tmp_path / "one").run()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


def test_a_topk_key_named_after_another_seed_set_is_refused_before_anything_is_built(stores, tmp_path):
    """The rollouts log under their seed set (dev/...): ranking checkpoints by test/success_rate
    would keep none, so it is one clear error naming the key and the fix, before training."""
    from hydra import compose, initialize_config_dir

    from diffusion_policy.workspace.train_workspace import TrainWorkspace

    overrides = [f"task.dataset_path={stores['lowdim']}", *COMMON, *SMALL["diffusion_unet"],
                 "training.num_epochs=1", "logging.mode=disabled", "checkpoint.topk.mode=max"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        old = compose(config_name="train_diffusion_unet_lowdim",
                      overrides=[*overrides, "checkpoint.topk.monitor_key=test/success_rate"])
        on_test = compose(config_name="train_diffusion_unet_lowdim",
                          overrides=[*overrides, "checkpoint.topk.monitor_key=test/success_rate",
                                     "task.env_runner.seed_set=test"])
        dev = compose(config_name="train_diffusion_unet_lowdim",
                      overrides=[*overrides, "checkpoint.topk.monitor_key=dev/success_rate"])
    with pytest.raises(TrainingConfigError) as e:
        TrainWorkspace(old, output_dir=tmp_path / "old").run()
    assert str(e.value) == ("checkpoint.topk.monitor_key=test/success_rate: the in-training "
                            "rollouts run on the 'dev' seeds (task.env_runner.seed_set) and log "
                            "dev/...; set checkpoint.topk.monitor_key=dev/success_rate")
    assert not (tmp_path / "old").exists()  # nothing was built or written
    TrainWorkspace(on_test, output_dir=tmp_path / "t").check_monitor_key()  # the set it names
    TrainWorkspace(dev, output_dir=tmp_path / "d").check_monitor_key()


def test_resume_continues_step_count_and_loss_curve_exactly(stores, tmp_path):
    args = ("train_diffusion_unet_lowdim", stores["lowdim"])
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    train(*args, full, "training.num_epochs=4")
    train(*args, resumed, "training.num_epochs=4", "training.stop_at_epoch=2")
    first = step_records(resumed)
    assert first[-1]["epoch"] == 1
    # what a run killed mid-epoch leaves past its last checkpoint: step lines and a cut line
    with open(resumed / "logs.jsonl", "a") as f:
        f.write(json.dumps({"global_step": first[-1]["global_step"] + 1, "train_loss": 9.0})
                + "\n{\"glob")
    proc = train(*args, resumed, "training.num_epochs=4", "training.resume=true")
    assert "resumed from" in proc.stdout

    a, b = read_log(full), read_log(resumed)
    assert [r["global_step"] for r in b if not r.get("epoch_end")] == \
        list(range(1, len(step_records(full)) + 1))
    assert a == b  # the killed epoch's lines are gone; every step's loss, lr and EMA decay, and every epoch's validation metrics

    ck_a = read_checkpoint(full / "checkpoints" / "latest.ckpt")
    ck_b = read_checkpoint(resumed / "checkpoints" / "latest.ckpt")
    assert ck_a.state["global_step"] == ck_b.state["global_step"] == len(step_records(full))
    assert ck_a.state["ema"] == ck_b.state["ema"]
    assert ck_a.state["lr_scheduler"] == ck_b.state["lr_scheduler"]
    for name in ck_a.model_state:
        assert torch.equal(ck_a.model_state[name], ck_b.model_state[name]), name
        assert torch.equal(ck_a.ema_state[name], ck_b.ema_state[name]), name
    names = lambda ck: [Path(e["path"]).name for e in ck.state["topk"]["entries"]]  # noqa: E731
    assert names(ck_a) == names(ck_b) and len(names(ck_a)) == 3
    assert sorted(p.name for p in (resumed / "checkpoints").glob("epoch=*.ckpt")) == \
        sorted(names(ck_b))


def test_wall_budget_leaves_after_the_epoch_with_a_checkpoint_and_says_so(stores, tmp_path):
    """training.max_wall_s (fixed-budget GPU jobs): the epoch that passes it is the last one, saved
    and summarised; every epoch line carries the run's elapsed time and ETA."""
    run = tmp_path / "run"
    proc = train("train_diffusion_unet_lowdim", stores["lowdim"], run, "training.num_epochs=5",
                 "training.checkpoint_every=10", "training.max_wall_s=0.001")
    assert "max_wall_s=0.001 reached after epoch 0" in proc.stdout
    assert re.search(r"epoch 0 \| step \d+ .*\| \d+m\d\ds elapsed, ETA \d+m\d\ds", proc.stdout)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["epochs"] == 1 and summary["stopped_early"] == "max_wall_s after 1 of 5 epochs"
    assert read_checkpoint(run / "checkpoints" / "latest.ckpt").state["epoch"] == 1


# --------------------------------------------------------------------------------------------
# checkpoints survive SIGKILL

WRITER = textwrap.dedent("""
    import sys, torch
    from diffusion_policy.common.checkpoint import save_checkpoint
    path = sys.argv[1]
    for version in range(10**6):
        big = {f"layer{i}.weight": torch.full((256, 1024), float(version)) for i in range(8)}
        save_checkpoint(path, model_state=big, config={"version": version},
                        state={"version": version, "rng": torch.get_rng_state()},
                        ema_state={"w": torch.full((4,), float(version))})
        print(version, flush=True)
""")


def test_sigkill_during_checkpoint_write_keeps_previous_checkpoint(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    path = tmp_path / "latest.ckpt"
    rng = random.Random(0)
    seen_versions = []
    for trial in range(4):
        proc = subprocess.Popen([sys.executable, str(script), str(path)], cwd=REPO, env=ENV,
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() != ""  # at least one checkpoint is complete
        time.sleep(rng.uniform(0.0, 0.4))  # each write takes ~10-50 ms: land anywhere in one
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        ckpt = read_checkpoint(path)
        version = ckpt.state["version"]
        assert ckpt.config == {"version": version}
        assert all(torch.all(t == version) for t in ckpt.model_state.values())
        assert torch.all(ckpt.ema_state["w"] == version)
        seen_versions.append(version)
    # leftover temp files from killed writes are never mistaken for the checkpoint
    assert all(p.name == "latest.ckpt" or p.name.startswith(".latest.ckpt.")
               for p in tmp_path.iterdir() if p.name != "writer.py")
    assert max(seen_versions) > 0


def test_checkpoint_refuses_truncated_or_foreign_files(tmp_path):
    good = save_checkpoint(tmp_path / "a.ckpt", model_state={"w": torch.ones(3)}, config={})
    data = good.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.ckpt"):
        read_checkpoint(tmp_path / "cut.ckpt")
    from safetensors.torch import save_file
    save_file({"w": torch.ones(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="not a ChicGrasp checkpoint"):
        read_checkpoint(tmp_path / "other.safetensors")
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(tmp_path / "missing.ckpt")


def test_optimizer_and_rng_state_round_trip_without_pickle():
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.99))
    model(torch.randn(2, 4)).sum().backward()
    opt.step()
    state = {"optimizer": opt.state_dict(), "np": np.random.get_state(),
             "py": random.getstate(), "t": (1, 2.5, None, "x")}
    tensors = {}
    skel = flatten_state(state, "state/", tensors)
    back = unflatten_state(json.loads(json.dumps(skel)), tensors)
    assert back["t"] == (1, 2.5, None, "x")
    assert back["np"][0] == "MT19937" and np.array_equal(back["np"][1], state["np"][1])
    opt2 = torch.optim.AdamW(model.parameters(), lr=1.0)
    opt2.load_state_dict(back["optimizer"])
    assert opt2.param_groups[0]["lr"] == 1e-3
    for p in model.parameters():
        assert torch.equal(opt2.state[p]["exp_avg"], opt.state[p]["exp_avg"])
    with pytest.raises(TypeError, match="without pickle"):
        flatten_state({"f": object()}, "state/", {})


@pytest.mark.parametrize("available", [True, False])
def test_fused_adamw_choice_follows_what_the_device_has(available, monkeypatch):
    """optimizer.fused: auto takes the fused kernel exactly where the device has it, true demands
    it, false keeps PyTorch's default (None), anything else is refused by name."""
    from diffusion_policy.workspace import train_workspace

    seen = []

    def has_kernel(device):
        seen.append(device)
        return available

    monkeypatch.setattr(train_workspace, "fused_adamw_available", has_kernel)
    dev = torch.device("cpu")
    assert use_fused_adamw("auto", dev) is (True if available else None)
    assert use_fused_adamw("AUTO", dev) is (True if available else None)
    assert seen == [dev, dev]  # asked about the device it was given
    assert use_fused_adamw(False, dev) is None
    if available:
        assert use_fused_adamw(True, dev) is True
    else:
        with pytest.raises(TrainingConfigError, match="optimizer.fused=true but this torch has no "
                                                      "fused AdamW for cpu"):
            use_fused_adamw(True, dev)
    for bad in ("yes", 1, None):
        with pytest.raises(TrainingConfigError, match="optimizer.fused is"):
            use_fused_adamw(bad, dev)


def test_fused_adamw_makes_the_loop_update_and_resumes_exactly():
    from diffusion_policy.workspace.train_workspace import fused_adamw_available

    torch.manual_seed(0)
    cpu = torch.device("cpu")
    if not fused_adamw_available(cpu):
        pytest.skip(f"torch {torch.__version__} has no fused AdamW kernel for the CPU")
    loop, fused = torch.nn.Linear(64, 32), torch.nn.Linear(64, 32)
    fused.load_state_dict(loop.state_dict())
    kw = dict(lr=1e-2, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    opt_loop = torch.optim.AdamW(loop.parameters(), **kw)
    opt_fused = torch.optim.AdamW(fused.parameters(), **kw, fused=True)
    x = torch.randn(16, 64)

    def step(model, opt):
        opt.zero_grad()
        model(x).square().mean().backward()
        opt.step()

    for _ in range(5):
        step(loop, opt_loop)
        step(fused, opt_fused)
    for a, b in zip(loop.parameters(), fused.parameters()):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
    tensors = {}
    skel = flatten_state({"optimizer": opt_fused.state_dict()}, "state/", tensors)
    resumed_model = copy.deepcopy(fused)
    resumed = torch.optim.AdamW(resumed_model.parameters(), **kw, fused=True)
    resumed.load_state_dict(unflatten_state(json.loads(json.dumps(skel)), tensors)["optimizer"])
    step(fused, opt_fused)
    step(resumed_model, resumed)
    for a, b in zip(fused.parameters(), resumed_model.parameters()):
        assert torch.equal(a, b)


def test_topk_keeps_the_best_k_and_reports_evictions():
    topk = TopKCheckpoints("dev/success_rate", mode="max", k=2)
    assert topk.filename(3, 0.5) == "epoch=0003-dev_success_rate=0.5000.ckpt"
    assert topk.add(0.2, "a") == [] and topk.add(0.5, "b") == []
    assert not topk.would_keep(0.1) and topk.would_keep(0.4)
    assert topk.add(0.4, "c") == ["a"]
    assert topk.best == {"value": 0.5, "path": "b"}
    # a tie goes to the newer checkpoint, in the ranking and at the bottom of it
    assert topk.would_keep(0.4) and topk.add(0.4, "d") == ["c"]
    assert topk.add(0.5, "e") == ["d"] and topk.best == {"value": 0.5, "path": "e"}
    low = TopKCheckpoints("val_loss", mode="min", k=1)
    assert low.add(0.3, "x") == [] and low.add(0.3, "y") == ["x"] and low.best["path"] == "y"


def test_topk_of_a_copied_run_folder_ranks_and_evicts_only_its_own_files(tmp_path):
    """A run folder copied (or moved) and resumed elsewhere: its ranking names the original's
    files, and evicting them deleted the original run's checkpoints (seen when continuing a
    finished run in a copy). It now ranks the copies in its own folder."""
    src, dst = tmp_path / "run" / "checkpoints", tmp_path / "run_more" / "checkpoints"
    src.mkdir(parents=True)
    topk = TopKCheckpoints("dev/success_rate", mode="max", k=2)
    for epoch, value in ((149, 0.87), (199, 0.8)):
        path = src / topk.filename(epoch, value)
        path.write_bytes(b"weights")
        topk.add(value, str(path))
    state = topk.state_dict()
    shutil.copytree(src, dst)
    resumed = TopKCheckpoints("dev/success_rate", mode="max", k=2)
    resumed.load_state_dict(state, dst)
    assert [Path(e["path"]).parent for e in resumed.entries] == [dst, dst]
    evicted = resumed.add(0.9, str(dst / resumed.filename(249, 0.9)))
    assert evicted == [str(dst / topk.filename(199, 0.8))]
    assert sorted(p.name for p in src.iterdir()) == sorted(
        [topk.filename(149, 0.87), topk.filename(199, 0.8)])  # the original run keeps its files
    (dst / topk.filename(149, 0.87)).unlink()  # a ranked file gone from the copy: dropped
    again = TopKCheckpoints("dev/success_rate", mode="max", k=2)
    again.load_state_dict(state, dst)
    assert [Path(e["path"]).name for e in again.entries] == [topk.filename(199, 0.8)]


# --------------------------------------------------------------------------------------------
# bad config or data: one clear line

def assert_one_line_error(proc, *needles):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, proc.stderr[-3000:]
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_shape_mismatch_between_shape_meta_and_store_is_one_clear_error(stores, tmp_path):
    proc = train("train_diffusion_unet_lowdim", stores["lowdim"], tmp_path / "run",
                 "task.shape_meta.obs.robot_joint_pos.shape=[7]", check=False)
    assert_one_line_error(proc, str(stores["lowdim"]), "robot_joint_pos", "[6]", "[7]",
                          "shape_meta")


def test_missing_store_key_is_one_clear_error(stores, tmp_path):
    proc = train("train_diffusion_unet_lowdim", stores["lowdim"], tmp_path / "run",
                 "+task.shape_meta.obs.oracle_carcass_pose={shape:[7],type:low_dim}",
                 check=False)
    assert_one_line_error(proc, str(stores["lowdim"]), "oracle_carcass_pose", "not in the store")


def test_store_mixing_cell_versions_is_one_clear_error(tmp_path):
    mixed = make_store(tmp_path / "mixed.zarr", image=False, first_cell_version=1)
    proc = train("train_diffusion_unet_lowdim", mixed, tmp_path / "run", check=False)
    assert_one_line_error(proc, str(mixed), "cell versions", "mixed in one store")


def test_unknown_config_key_is_refused_by_name(stores, tmp_path):
    proc = train("train_diffusion_unet_lowdim", stores["lowdim"], tmp_path / "run",
                 "training.num_epochz=3", check=False)
    assert proc.returncode != 0 and "num_epochz" in proc.stderr
    assert "Traceback" not in proc.stderr
