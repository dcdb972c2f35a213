"""Data-parallel training on CPU (gloo): 2 processes solve the same problem as 1, exactly resumable.

The launches are the documented commands (``accelerate launch --multi_gpu --num_processes 2
train.py ...`` and ``torchrun --nproc_per_node 2 train.py ...``) on the synthetic store of
tests/test_training.py. bf16/fp16 and NCCL need a GPU and are not exercised here.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from diffusion_policy.common.checkpoint import load_policy, read_checkpoint
from diffusion_policy.workspace.distributed import LaunchError, prepare_launch_args

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_training import (COMMON, ENV, REPO, SMALL, lowdim_obs, make_store,  # noqa: E402
                           read_log, step_records)

BIN = Path(sys.executable).parent
# The 1-process / 2-process match: LSTM-GMM low-dim (its loss is a deterministic function of the
# batch: no dropout, no noise, no augmentation), global batch 8 split 2 x 4, gradient
# accumulation 2 (so accumulation steps skip the all-reduce), gradient clipping on.
MATCH = [*COMMON, *SMALL["lstm_gmm"], "dataloader.batch_size=8", "dataloader.drop_last=true",
         "training.gradient_accumulate_every=2", "training.grad_clip_norm=1.0",
         "training.num_epochs=2"]
# float32 sums in another order (two half-batch means all-reduced vs one full-batch mean) differ
# by ~1 ulp per step; measured |diff| <= 1e-6 on losses ~5 (2e-7 relative). 1e-5 relative keeps a
# 50x margin and is far below what a real mismatch gives: with the forward bypassing the DDP
# wrapper (no gradient sync) the losses differ by 1.3e-4 relative within these 14 steps.
LOSS_RTOL = 1e-5
WEIGHT_ATOL = 1e-6  # measured 1.5e-8


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_store(tmp_path_factory.mktemp("ddp") / "lowdim.zarr", image=False)


def launch(cmd: list[str], config: str, store: Path, run_dir: Path, *overrides: str,
           check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    args = [*cmd, "train.py", f"--config-name={config}", f"task.dataset_path={store}",
            f"hydra.run.dir={run_dir}", *overrides]
    proc = subprocess.run(args, cwd=REPO, env=env or ENV, capture_output=True, text=True,
                          timeout=240)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}"
                             f"\n{proc.stderr[-6000:]}")
    return proc


ONE = [sys.executable]
ACCELERATE_2 = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2",
                "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"]
TORCHRUN_2 = [str(BIN / "torchrun"), "--nproc_per_node", "2"]


def test_two_processes_match_one_process_and_checkpoint_loads(store, tmp_path):
    single, ddp = tmp_path / "single", tmp_path / "ddp"
    launch(ONE, "train_lstm_gmm_lowdim", store, single, *MATCH)
    proc = launch(ACCELERATE_2, "train_lstm_gmm_lowdim", store, ddp, *MATCH)
    assert "data parallel: 2 process(es)" in proc.stdout and "global batch 8 = 2 x 4" in proc.stdout

    a, b = step_records(single), step_records(ddp)
    # rank 0 alone logs: one line per optimizer step, no duplicates from rank 1
    assert [r["global_step"] for r in b] == [r["global_step"] for r in a] == \
        list(range(1, len(a) + 1)) and len(a) >= 10
    la, lb = np.array([r["train_loss"] for r in a]), np.array([r["train_loss"] for r in b])
    np.testing.assert_allclose(lb, la, rtol=LOSS_RTOL, atol=0)
    np.testing.assert_allclose([r["grad_norm"] for r in b], [r["grad_norm"] for r in a],
                               rtol=1e-4)
    assert [r["lr"] for r in b] == pytest.approx([r["lr"] for r in a], rel=1e-12)
    ea = [r for r in read_log(single) if r.get("epoch_end")]
    eb = [r for r in read_log(ddp) if r.get("epoch_end")]
    assert [r["epoch"] for r in eb] == [0, 1]
    np.testing.assert_allclose([r["val_loss"] for r in eb], [r["val_loss"] for r in ea],
                               rtol=1e-4)

    ck_a = read_checkpoint(single / "checkpoints" / "latest.ckpt")
    ck_b = read_checkpoint(ddp / "checkpoints" / "latest.ckpt")
    assert set(ck_a.model_state) == set(ck_b.model_state)  # unwrapped: no "module." prefix
    for name, value in ck_a.model_state.items():
        torch.testing.assert_close(ck_b.model_state[name], value, rtol=0, atol=WEIGHT_ATOL)
    assert ck_b.state["world_size"] == 2 and len(ck_b.state["rng_per_rank"]) == 2

    # the checkpoint written under DDP is an ordinary single-process policy
    policy = load_policy(ddp / "checkpoints" / "latest.ckpt", "cpu")
    with torch.inference_mode():
        out = policy.predict_action(lowdim_obs(batch=3, n_obs_steps=10))
    assert out["action"].shape == (3, 1, 5)
    assert set(torch.unique(out["action"][..., 3:]).tolist()) <= {0.0, 1.0}
    # only rank 0 wrote Hydra's copy of the config: one run dir, no per-rank folders
    assert sorted(p.name for p in ddp.iterdir()) == sorted(p.name for p in single.iterdir())


RESUME = [*COMMON, *SMALL["diffusion_unet"], "training.num_epochs=3", "training.max_train_steps=3",
          "training.max_val_steps=1"]


# Three 2-process launches (~100 s on 2 cores): `make test-all`. The default run keeps the
# 1-process / 2-process match above and the exact 1-process resume (tests/test_training.py).
@pytest.mark.slow
def test_resume_under_ddp_continues_exactly(store, tmp_path):
    """Diffusion draws per-rank noise: only restoring every rank's RNG makes this exact."""
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    launch(TORCHRUN_2, "train_diffusion_unet_lowdim", store, full, *RESUME)
    launch(TORCHRUN_2, "train_diffusion_unet_lowdim", store, resumed, *RESUME,
           "training.stop_at_epoch=1")
    st = read_checkpoint(resumed / "checkpoints" / "latest.ckpt").state
    rank0, rank1 = st["rng_per_rank"]
    assert not torch.equal(rank0["torch"], rank1["torch"])  # each rank has its own stream
    proc = launch(TORCHRUN_2, "train_diffusion_unet_lowdim", store, resumed, *RESUME,
                  "training.resume=true")
    assert "resumed from" in proc.stdout
    assert read_log(full) == read_log(resumed)  # every step's loss, lr, EMA decay and val metric
    ck_a = read_checkpoint(full / "checkpoints" / "latest.ckpt")
    ck_b = read_checkpoint(resumed / "checkpoints" / "latest.ckpt")
    for name in ck_a.model_state:
        assert torch.equal(ck_a.model_state[name], ck_b.model_state[name]), name
        assert torch.equal(ck_a.ema_state[name], ck_b.ema_state[name]), name


# --------------------------------------------------------------------------------------------
# refusals: one clear line, before anything is written

def one_error_line(proc) -> str:
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, proc.stderr[-3000:]
    return lines[0]


def test_launcher_without_explicit_run_dir_is_refused(store, tmp_path):
    env = {**ENV, "WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}
    proc = subprocess.run([sys.executable, "train.py", "--config-name=train_lstm_gmm_lowdim",
                           f"task.dataset_path={store}"], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    line = one_error_line(proc)
    assert "WORLD_SIZE=2" in line and "hydra.run.dir=" in line
    assert "training" not in proc.stdout  # refused before Hydra made a run dir


def test_prepare_launch_args():
    one = {"WORLD_SIZE": "1"}
    assert prepare_launch_args(["a=1"], one) == ["a=1"]
    two0 = {"WORLD_SIZE": "2", "RANK": "0"}
    two1 = {"WORLD_SIZE": "2", "RANK": "1"}
    assert prepare_launch_args(["hydra.run.dir=x"], two0) == ["hydra.run.dir=x"]
    assert prepare_launch_args(["hydra.run.dir=x"], two1) == \
        ["hydra.run.dir=x", "hydra.output_subdir=null", "hydra/job_logging=none"]
    with pytest.raises(LaunchError, match="hydra.run.dir"):
        prepare_launch_args(["a=1"], two0)
    with pytest.raises(LaunchError, match="own clock"):
        prepare_launch_args(["hydra.run.dir=data/outputs/${now:%H.%M.%S}"], two1)
    with pytest.raises(LaunchError, match="multirun"):
        prepare_launch_args(["-m", "hydra.run.dir=x"], two0)


def test_mixed_precision_on_cpu_is_refused(store, tmp_path):
    proc = launch(ONE, "train_lstm_gmm_lowdim", store, tmp_path / "run", *COMMON,
                  "training.mixed_precision=bf16", check=False,
                  env={**ENV, "CUDA_VISIBLE_DEVICES": ""})
    line = one_error_line(proc)
    assert "training.mixed_precision=bf16" in line and "training.mixed_precision=no" in line
    assert not (tmp_path / "run" / "logs.jsonl").exists()
