"""The one training workspace for every ChicGrasp policy (diffusion, IBC, LSTM-GMM).

A policy is a Hydra config group; nothing here branches on which one it is. The loop reads as
the algorithm: ``train_epoch`` -> ``validate`` -> ``rollout`` -> ``save_checkpoints``. Every piece
of state that matters for an exact resume lives on ``self`` and goes into the checkpoint (model,
EMA and its step counter, optimizer, LR scheduler, step, epoch, top-k bookkeeping, RNG states).
Builders (``build_policy``, ``build_optimizer``, ``build_dataloaders``...) are separate methods and
all file/console I/O goes through ``self.is_main_process``, so a distributed launcher can wrap
them without a second workspace.
"""
from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tqdm import tqdm

from diffusion_policy.common.checkpoint import (atomic_write_bytes, capture_rng_state,
                                                read_checkpoint, restore_rng_state,
                                                save_checkpoint)
from diffusion_policy.model.diffusion.ema import EMAModel


class TrainingConfigError(ValueError):
    """A training config value that cannot work (named key, and the fix)."""


# ---------------------------------------------------------------------------------------------
# Small helpers with one job each.

def pick_device(name: str) -> torch.device:
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(name).startswith("cuda") and not torch.cuda.is_available():
        raise TrainingConfigError(f"training.device={name} but CUDA is not available here; use "
                                  f"training.device=auto or cpu")
    return torch.device(name)


def instantiate_node(node, **kwargs):
    """Hydra ``instantiate``, re-raising our own config/data errors as they are (Hydra wraps every
    constructor error in an InstantiationException whose text buries the one line that matters)."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        if isinstance(e.__cause__, user_error_types()):
            raise e.__cause__ from None
        raise


def user_error_types() -> tuple[type[Exception], ...]:
    """Errors a user fixes in the config or the data; train.py reports them as one line."""
    from diffusion_policy.common.checkpoint import CheckpointError
    from diffusion_policy.common.replay_buffer import ReplayBufferError
    from diffusion_policy.dataset.replay_dataset import DatasetConfigError

    errors = [DatasetConfigError, ReplayBufferError, CheckpointError, TrainingConfigError]
    try:  # the policies' shape_meta checks (encoder module)
        from diffusion_policy.model.vision.obs_encoder import ShapeMetaError

        errors.append(ShapeMetaError)
    except ImportError:
        pass
    return tuple(errors)


def move_to(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """``module.to(device)``, skipped when every tensor already lives there (no needless copy)."""
    tensors = list(module.parameters()) + list(module.buffers())
    if all(t.device == device for t in tensors):
        return module
    return module.to(device)


def fused_adamw_available(device: torch.device) -> bool:
    """This torch build has the fused AdamW kernel for ``device`` (CPU and CUDA in torch >= 2.4)."""
    try:
        torch.optim.AdamW([torch.zeros(1, device=device, requires_grad=True)], fused=True)
    except (RuntimeError, TypeError, ValueError):
        return False
    return True


def use_fused_adamw(choice, device: torch.device) -> bool | None:
    """``optimizer.fused`` -> AdamW's ``fused`` argument. The fused kernel makes one pass over
    all weights per step (the same update, a few times faster than the per-tensor loop on a
    CPU); ``auto`` takes it where the device has it, false keeps PyTorch's default."""
    if isinstance(choice, str) and choice.lower() == "auto":
        return True if fused_adamw_available(device) else None
    if not isinstance(choice, bool):
        raise TrainingConfigError(f"optimizer.fused is {choice!r}; use auto, true or false")
    if choice and not fused_adamw_available(device):
        raise TrainingConfigError(f"optimizer.fused=true but this torch has no fused AdamW for "
                                  f"{device}; set optimizer.fused=auto or false")
    return True if choice else None


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def to_device(x, device: torch.device, non_blocking: bool = False):
    if isinstance(x, torch.Tensor):
        return x.to(device, non_blocking=non_blocking)
    if isinstance(x, Mapping):
        return {k: to_device(v, device, non_blocking) for k, v in x.items()}
    return x


def scalar_log(log: Mapping | None) -> dict[str, float]:
    """Policy log dicts may hold tensors; keep finite-able scalars as floats."""
    out = {}
    for k, v in (log or {}).items():
        if isinstance(v, torch.Tensor) and v.numel() == 1:
            out[k] = float(v.detach())
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = float(v)
    return out


def json_safe(record: Mapping) -> dict:
    """NaN/inf -> None, so logs.jsonl and summary.json stay strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in record.items()}


def metric_slug(key: str) -> str:
    return key.replace("/", "_")


def _clock(seconds: float) -> str:
    m = int(round(seconds)) // 60
    return f"{m // 60}h{m % 60:02d}m" if m >= 60 else f"{m}m{int(round(seconds)) % 60:02d}s"


def _eta(elapsed_s: float, epochs_done: int, epochs_left: int) -> str:
    """``"12m03s elapsed, ETA 1h05m"``: this session's mean epoch time (validation and rollouts
    included) times the epochs still to run."""
    eta = elapsed_s / max(epochs_done, 1) * epochs_left
    return f"{_clock(elapsed_s)} elapsed, ETA {_clock(eta)}"


class TopKCheckpoints:
    """Keeps the k best checkpoints by one metric; the bookkeeping is plain JSON-able data."""

    def __init__(self, monitor_key: str, mode: str = "min", k: int = 3):
        if mode not in ("min", "max"):
            raise TrainingConfigError(f"checkpoint.topk.mode must be 'min' or 'max', got {mode!r}")
        if k < 0:
            raise TrainingConfigError(f"checkpoint.topk.k must be >= 0, got {k}")
        self.monitor_key, self.mode, self.k = monitor_key, mode, int(k)
        self.entries: list[dict] = []  # [{"value": float, "path": str}], best first

    def _better(self, a: float, b: float) -> bool:
        return a < b if self.mode == "min" else a > b

    def filename(self, epoch: int, value: float) -> str:
        return f"epoch={epoch:04d}-{metric_slug(self.monitor_key)}={value:.4f}.ckpt"

    def would_keep(self, value: float) -> bool:
        if self.k == 0 or value is None or not math.isfinite(value):
            return False
        # a tie with the worst kept one: the newer checkpoint (more training, the same score)
        return len(self.entries) < self.k or not self._better(self.entries[-1]["value"], value)

    def add(self, value: float, path: str) -> list[str]:
        """Register a saved checkpoint; returns the paths that fell out of the top k. Among equal
        values the newest ranks first (rollout success over a few episodes ties often: then the
        checkpoint trained longer is the one to keep and to evaluate)."""
        self.entries = [e for e in self.entries if e["path"] != path]
        self.entries.insert(0, {"value": float(value), "path": str(path)})
        self.entries.sort(key=lambda e: e["value"], reverse=(self.mode == "max"))  # stable
        evicted = [e["path"] for e in self.entries[self.k:]]
        self.entries = self.entries[:self.k]
        return evicted

    @property
    def best(self) -> dict | None:
        return self.entries[0] if self.entries else None

    def state_dict(self) -> dict:
        return {"monitor_key": self.monitor_key, "mode": self.mode, "k": self.k,
                "entries": list(self.entries)}

    def load_state_dict(self, state: Mapping, checkpoint_dir: Path | None = None) -> None:
        # A kill between saving a top-k file and publishing latest.ckpt can leave bookkeeping
        # that names a deleted file: keep only entries whose file still exists.
        if (state.get("monitor_key"), state.get("mode")) != (self.monitor_key, self.mode):
            self.entries = []  # ranked by another metric: start a fresh ranking
            return
        entries = [dict(e) for e in state.get("entries", [])]
        if checkpoint_dir is not None:
            # the ranking is of this run's files: a run folder copied or moved elsewhere and
            # resumed there ranks (and evicts) its own copies, never the files it came from
            for e in entries:
                e["path"] = str(Path(checkpoint_dir) / Path(e["path"]).name)
        self.entries = [e for e in entries if Path(e["path"]).exists()]


class JsonLinesLog:
    """``logs.jsonl``: one JSON object per line, appended and flushed as training goes."""

    def __init__(self, path: Path):
        self.path = path
        self._f = None

    def truncate_after(self, global_step: int) -> None:
        """Drop lines a killed run wrote past the checkpoint we resume from (rewritten atomically)."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by the kill
            if rec.get("global_step", 0) <= global_step:
                kept.append(line)
        atomic_write_bytes(self.path, ("\n".join(kept) + ("\n" if kept else "")).encode())

    def log(self, record: Mapping) -> None:
        if self._f is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a", buffering=1)
        self._f.write(json.dumps(json_safe(record)) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class WandbLog:
    """wandb behind ``logging.mode`` (online / offline / disabled); ``WANDB_MODE`` wins."""

    def __init__(self, cfg: DictConfig, output_dir: Path, config: dict, run_id: str | None):
        self.run = None
        mode = os.environ.get("WANDB_MODE") or cfg.logging.mode
        if mode == "disabled":
            return
        import wandb

        self.run = wandb.init(mode=mode, dir=str(output_dir), project=cfg.logging.project,
                              name=cfg.logging.get("name"), group=cfg.logging.get("group"),
                              tags=list(cfg.logging.get("tags") or []), config=config,
                              id=run_id, resume="allow" if run_id else None)

    @property
    def run_id(self) -> str | None:
        return None if self.run is None else self.run.id

    def log(self, metrics: Mapping, step: int) -> None:
        if self.run is not None:
            self.run.log({k: v for k, v in metrics.items() if isinstance(v, (int, float))},
                         step=step)

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()


# ---------------------------------------------------------------------------------------------

class TrainWorkspace:
    """Trains the policy of ``cfg.policy`` on ``cfg.task``'s demonstrations into ``output_dir``."""

    LATEST = "latest.ckpt"

    def __init__(self, cfg: DictConfig, output_dir: str | os.PathLike):
        self.cfg = cfg
        self.output_dir = Path(output_dir)
        self.checkpoint_dir = self.output_dir / "checkpoints"
        self.device = pick_device(cfg.training.device)
        # state that an exact resume restores
        self.global_step = 0
        self.epoch = 0
        topk = cfg.checkpoint.topk
        self.topk = TopKCheckpoints(topk.monitor_key, topk.mode, topk.k)
        self.wandb_run_id: str | None = None
        self.model = None
        self.ema: EMAModel | None = None
        self.optimizer = None
        self.lr_scheduler = None
        self.dataloader_generator = torch.Generator()
        self._json = JsonLinesLog(self.output_dir / "logs.jsonl")
        self._wandb: WandbLog | None = None
        self._history: list[dict] = []
        self._pending_rng: dict | None = None
        self.cell_version: int | None = None  # of the training store (set by run)

    # ------------------------------------------------------------------ distributed hooks
    @property
    def is_main_process(self) -> bool:
        """Rank 0 under a distributed launcher; all file and console output checks this."""
        return True

    def print(self, *args) -> None:
        if self.is_main_process:
            print(*args, flush=True)

    # A distributed workspace (workspace/distributed.py) overrides these; one process runs them
    # as the plain steps they are.
    def fit_normalizer(self, dataset):
        return dataset.get_normalizer()

    def forward_loss(self, batch, sync_gradients: bool = True):
        """One micro-batch's training loss; ``sync_gradients`` is false on accumulation steps
        whose gradients need no cross-process reduction yet."""
        return self.model.compute_loss(batch)

    def backward(self, loss: torch.Tensor) -> None:
        loss.backward()

    def mean_over_processes(self, loss: torch.Tensor) -> float:
        return float(loss.detach())

    def clip_grad_norm(self, max_norm: float) -> float:
        return float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), max_norm))

    # ------------------------------------------------------------------ builders
    def build_datasets(self):
        dataset = instantiate_node(self.cfg.task.dataset)
        val_dataset = dataset.get_validation_dataset()
        if len(dataset) == 0:
            raise TrainingConfigError(f"{self.cfg.task.dataset.zarr_path}: no training windows "
                                      f"(episodes shorter than the horizon?); lower horizon or "
                                      f"record longer demos")
        return dataset, val_dataset

    def build_dataloaders(self, dataset, val_dataset):
        use_cuda = self.device.type == "cuda"

        def loader(ds, node, shuffle: bool, generator=None):
            workers = int(node.num_workers)
            return torch.utils.data.DataLoader(
                ds, batch_size=int(node.batch_size), shuffle=shuffle, num_workers=workers,
                pin_memory=bool(node.get("pin_memory", True)) and use_cuda,
                persistent_workers=bool(node.get("persistent_workers", True)) and workers > 0,
                drop_last=bool(node.get("drop_last", False)), generator=generator)

        train = loader(dataset, self.cfg.dataloader, shuffle=True,
                       generator=self.dataloader_generator)
        val = loader(val_dataset, self.cfg.val_dataloader, shuffle=False) \
            if len(val_dataset) > 0 else None
        return train, val

    def build_policy(self, normalizer):
        """The configured policy on the training device, with the speed-ups that device supports
        applied from outside the model classes (``accel.prepare_training``: GEMM convolution
        gradients on a CPU), before the optimizer and the EMA copy exist."""
        from diffusion_policy.accel import prepare_training

        policy = instantiate_node(self.cfg.policy)
        policy.set_normalizer(normalizer)
        policy = move_to(policy, self.device)
        try:
            applied = prepare_training(policy, self.device, self.cfg.training.get("gemm_conv_grad", "auto"))
        except ValueError as e:
            raise TrainingConfigError(str(e)) from None
        if applied:
            self.print(f"{self.device} speed-ups: {', '.join(sorted(applied))}")
        return policy

    def build_ema(self, policy) -> EMAModel | None:
        node = self.cfg.ema
        if not node.enabled:
            return None
        return EMAModel(policy, update_after_step=node.update_after_step,
                        inv_gamma=node.inv_gamma, power=node.power, min_value=node.min_value,
                        max_value=node.max_value)

    def build_optimizer(self, policy):
        node = self.cfg.optimizer
        params = [p for p in policy.parameters() if p.requires_grad]
        return torch.optim.AdamW(params, lr=node.lr, betas=tuple(node.betas), eps=node.eps,
                                 weight_decay=node.weight_decay,
                                 fused=use_fused_adamw(node.get("fused", "auto"), self.device))

    def optimizer_steps_per_epoch(self, train_loader) -> int:
        n = len(train_loader)
        if self.cfg.training.max_train_steps:
            n = min(n, int(self.cfg.training.max_train_steps))
        return max(1, n // int(self.cfg.training.gradient_accumulate_every))

    def build_lr_scheduler(self, optimizer, steps_per_epoch: int):
        from diffusers.optimization import get_scheduler

        t = self.cfg.training
        return get_scheduler(t.lr_scheduler, optimizer=optimizer,
                             num_warmup_steps=int(t.lr_warmup_steps),
                             num_training_steps=steps_per_epoch * int(t.num_epochs))

    def build_env_runner(self):
        node = self.cfg.task.get("env_runner")
        if node is None or not self.cfg.training.rollout_every:
            return None
        return instantiate_node(node, output_dir=str(self.output_dir / "rollouts"))

    # ------------------------------------------------------------------ checkpoints
    @property
    def eval_policy(self):
        """The weights we evaluate and ship: the EMA copy when training keeps one."""
        return self.ema.averaged_model if self.ema is not None else self.model

    def resolved_config(self) -> dict:
        return OmegaConf.to_container(self.cfg, resolve=True)

    def training_state(self, metrics: Mapping | None = None) -> dict:
        return {
            "global_step": self.global_step,
            "epoch": self.epoch,
            "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "topk": self.topk.state_dict(),
            "rng": capture_rng_state(),
            "dataloader_generator": self.dataloader_generator.get_state(),
            "wandb_run_id": self.wandb_run_id,
            "metrics": {k: v for k, v in (metrics or {}).items()
                        if isinstance(v, (int, float, str))},
        }

    def save_checkpoint(self, path: Path, metrics: Mapping | None = None) -> Path:
        if not self.is_main_process:
            return path
        return save_checkpoint(
            path, model_state=self.model.state_dict(), config=self.resolved_config(),
            state=self.training_state(metrics),
            ema_state=self.ema.averaged_model.state_dict() if self.ema is not None else None,
            provenance={"cell_version": self.cell_version,  # of the demos (None: real ones)
                        "dataset": str(self.cfg.task.dataset.zarr_path)})

    def load_training_state(self, path: Path) -> None:
        ckpt = read_checkpoint(path, device="cpu")
        st = ckpt.state
        self.model.load_state_dict(ckpt.model_state)
        if self.ema is not None:
            if ckpt.ema_state is None:
                raise TrainingConfigError(f"{path} has no EMA weights but ema.enabled=true; "
                                          f"resume with ema.enabled=false or start a new run")
            self.ema.averaged_model.load_state_dict(ckpt.ema_state)
            self.ema.load_state_dict(st["ema"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.lr_scheduler.load_state_dict(st["lr_scheduler"])
        self.topk.load_state_dict(st["topk"], self.checkpoint_dir)
        self.global_step = int(st["global_step"])
        self.epoch = int(st["epoch"])
        self.wandb_run_id = st.get("wandb_run_id")
        self.dataloader_generator.set_state(st["dataloader_generator"])
        # Restored by run() just before the first epoch, after every builder has drawn from them.
        self._pending_rng = st["rng"]

    # ------------------------------------------------------------------ the loop's steps
    def train_epoch(self, train_loader) -> dict:
        t = self.cfg.training
        accumulate = int(t.gradient_accumulate_every)
        max_batches = int(t.max_train_steps) * accumulate if t.max_train_steps else None
        self.model.train()
        losses = []
        bar = tqdm(train_loader, desc=f"epoch {self.epoch}", leave=False, mininterval=1.0,
                   disable=not self.is_main_process or not t.get("progress", True))
        self.optimizer.zero_grad(set_to_none=True)
        for batch_idx, batch in enumerate(bar):
            if max_batches is not None and batch_idx >= max_batches:
                break
            batch = to_device(batch, self.device, non_blocking=True)
            loss, log = self.forward_loss(batch,
                                          sync_gradients=(batch_idx + 1) % accumulate == 0)
            self.backward(loss / accumulate)
            losses.append(self.mean_over_processes(loss))
            if (batch_idx + 1) % accumulate != 0:
                continue
            grad_norm = None
            if t.grad_clip_norm:
                grad_norm = self.clip_grad_norm(float(t.grad_clip_norm))
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.lr_scheduler.step()
            if self.ema is not None:
                self.ema.step(self.model)
            self.global_step += 1
            record = {"global_step": self.global_step, "epoch": self.epoch,
                      "train_loss": float(np.mean(losses[-accumulate:])),
                      "lr": self.lr_scheduler.get_last_lr()[0], **scalar_log(log)}
            if grad_norm is not None:
                record["grad_norm"] = grad_norm
            if self.ema is not None:
                record["ema_decay"] = self.ema.decay
            bar.set_postfix(loss=f"{record['train_loss']:.4f}", refresh=False)
            self.log(record)
        return {"train_loss": float(np.mean(losses)) if losses else float("nan")}

    @torch.no_grad()
    def validate(self, val_loader) -> dict:
        """Validation loss, and action MSE of ``predict_action`` against the demonstrations."""
        if val_loader is None:
            return {}
        t = self.cfg.training
        policy = self.eval_policy
        policy.eval()
        losses, sq_err, pos_err, jaw_hits, n_mse_batches = [], [], [], [], 0
        for batch_idx, batch in enumerate(val_loader):
            if t.max_val_steps and batch_idx >= int(t.max_val_steps):
                break
            batch = to_device(batch, self.device)
            loss, _ = policy.compute_loss(batch)
            losses.append(float(loss))
            if n_mse_batches < int(t.action_mse_batches):
                policy.reset()
                pred = policy.predict_action(batch["obs"])["action_pred"]
                # where action_pred sits in the sample (0 for diffusion, n_obs_steps - 1 for
                # IBC and LSTM-GMM, which predict from the last observation frame on)
                off = int(getattr(policy, "action_pred_offset", 0))
                gt = batch["action"][:, off:off + pred.shape[1]]
                err = (pred - gt) ** 2
                sq_err.append(float(err.mean()))
                pos_err.append(float(err[..., :3].mean()))
                jaw_hits.append(float(((pred[..., 3:] > 0.5) == (gt[..., 3:] > 0.5))
                                      .float().mean()))
                n_mse_batches += 1
        policy.reset()
        out = {"val_loss": float(np.mean(losses))} if losses else {}
        if sq_err:
            out.update(val_action_mse=float(np.mean(sq_err)), val_pos_mse=float(np.mean(pos_err)),
                       val_jaw_accuracy=float(np.mean(jaw_hits)))
        return out

    @torch.no_grad()
    def rollout(self, env_runner) -> dict:
        """Run the policy in the simulated cell (success per exemplar, a video)."""
        policy = self.eval_policy
        policy.eval()
        policy.reset()
        result = env_runner.run(policy)
        policy.reset()
        return {k: v for k, v in dict(result).items()
                if isinstance(v, (int, float, str)) and not isinstance(v, bool)}

    def save_checkpoints(self, metrics: Mapping) -> None:
        """Top-k by ``checkpoint.topk.monitor_key`` (when measured this epoch), then latest."""
        if not self.is_main_process:
            return
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        value = metrics.get(self.topk.monitor_key)
        if isinstance(value, (int, float)) and self.topk.would_keep(float(value)):
            path = self.checkpoint_dir / self.topk.filename(self.epoch - 1, float(value))
            evicted = self.topk.add(float(value), str(path))
            self.save_checkpoint(path, metrics)
            for old in evicted:
                Path(old).unlink(missing_ok=True)
        if self.cfg.checkpoint.save_last:
            self.save_checkpoint(self.checkpoint_dir / self.LATEST, metrics)

    def log(self, record: Mapping) -> None:
        if not self.is_main_process:
            return
        self._json.log(record)
        if self._wandb is not None:
            self._wandb.log(record, step=record["global_step"])

    def adopt_cell_overrides(self, recorded: dict) -> None:
        """The demos' sim cell overrides (``generate_sim_demos --cell``) go under the rollouts'
        ``task.env_runner.cell``, whose own keys win: in-training rollouts, and ``eval_sim`` and
        ``benchmarks/cycle_time.py`` later (they read the checkpoint's), run the cell the policy
        was shown."""
        node = self.cfg.task.get("env_runner")
        if not recorded or node is None:
            return
        configured = OmegaConf.to_container(node.get("cell") or {}, resolve=True)
        merged = OmegaConf.to_container(OmegaConf.merge(recorded, configured), resolve=True)
        if merged != configured:
            with open_dict(node):
                node.cell = merged
            self.print(f"task.env_runner.cell: the demos' sim cell overrides {recorded} "
                       "(recorded in the store) apply to rollouts and evaluation")

    # ------------------------------------------------------------------ run
    def set_num_threads(self, n) -> None:
        """``training.num_threads``: torch's CPU threads in this process (null: torch's default,
        one per core). On a 2-core machine shared with another job, 1: two torch threads on a busy
        core ran the low-dim training about 10x slower there."""
        if n is None:
            return
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise TrainingConfigError(f"training.num_threads is {n!r}; use a whole number >= 1, "
                                      f"or null for torch's default (one thread per core)")
        torch.set_num_threads(n)
        self.print(f"torch CPU threads: {n} (training.num_threads)")

    def check_monitor_key(self) -> None:
        """A top-k key named after a seed set (``dev/success_rate``) must name the set the
        in-training rollouts run on: they log their metrics under it, and a run ranked by a key
        it never logs would keep no top-k checkpoint. Checked before anything is built."""
        from diffusion_policy.env.sim_protocol import SEED_SETS

        key = str(self.cfg.checkpoint.topk.monitor_key)
        prefix, _, rest = key.partition("/")
        node = self.cfg.task.get("env_runner")
        if not rest or prefix not in SEED_SETS or node is None:
            return
        from diffusion_policy.env_runner.sim_runner import DEFAULT_SEED_SET

        seed_set = str(node.get("seed_set") or DEFAULT_SEED_SET)
        if prefix != seed_set:
            raise TrainingConfigError(
                f"checkpoint.topk.monitor_key={key}: the in-training rollouts run on the "
                f"{seed_set!r} seeds (task.env_runner.seed_set) and log {seed_set}/...; set "
                f"checkpoint.topk.monitor_key={seed_set}/{rest}")

    def run(self) -> dict:
        cfg, t = self.cfg, self.cfg.training
        started = time.monotonic()
        self.set_num_threads(t.get("num_threads"))
        self.check_monitor_key()
        seed_everything(int(t.seed))
        self.dataloader_generator.manual_seed(int(t.seed))

        dataset, val_dataset = self.build_datasets()
        self.cell_version = getattr(dataset, "cell_version", None)
        self.adopt_cell_overrides(getattr(dataset, "cell_overrides", None) or {})
        normalizer = self.fit_normalizer(dataset)
        self.model = self.build_policy(normalizer)
        self.ema = self.build_ema(self.model)
        train_loader, val_loader = self.build_dataloaders(dataset, val_dataset)
        self.optimizer = self.build_optimizer(self.model)
        self.lr_scheduler = self.build_lr_scheduler(
            self.optimizer, self.optimizer_steps_per_epoch(train_loader))

        latest = self.checkpoint_dir / self.LATEST
        if t.resume and latest.exists():
            self.load_training_state(latest)
            if self.is_main_process:
                self._json.truncate_after(self.global_step)
            self.print(f"resumed from {latest} at epoch {self.epoch}, step {self.global_step}")
        elif t.resume:
            self.print(f"training.resume=true but {latest} does not exist: starting a new run")
        env_runner = self.build_env_runner()
        if self.is_main_process:
            self.output_dir.mkdir(parents=True, exist_ok=True)
            self._wandb = WandbLog(cfg, self.output_dir, self.resolved_config(), self.wandb_run_id)
            self.wandb_run_id = self._wandb.run_id
        self.print(f"training {cfg.policy._target_} on {dataset.zarr_path}: "
                   f"{dataset.n_train_episodes} train / {dataset.n_val_episodes} val episodes, "
                   f"{len(dataset)} windows, device {self.device}, output {self.output_dir}")

        if self._pending_rng is not None:
            restore_rng_state(self._pending_rng)
            self._pending_rng = None
        num_epochs = int(t.num_epochs)
        stop_at = int(t.stop_at_epoch) if t.get("stop_at_epoch") is not None else num_epochs
        metrics: dict[str, Any] = {}
        first_epoch, loop_started = self.epoch, time.monotonic()
        self.stopped_early: str | None = None
        try:
            while self.epoch < min(num_epochs, stop_at):
                metrics = {"epoch": self.epoch, **self.train_epoch(train_loader)}
                if self._due(t.val_every) or self._last_epoch():
                    metrics.update(self.validate(val_loader))
                if env_runner is not None and (self._due(t.rollout_every) or self._last_epoch()):
                    metrics.update(self.rollout(env_runner))
                self.epoch += 1
                metrics["global_step"] = self.global_step
                self.log({**metrics, "epoch_end": True})
                self._history.append(metrics)
                max_wall = t.get("max_wall_s")
                out_of_time = bool(max_wall) and time.monotonic() - started >= float(max_wall)
                if (self.epoch % int(t.checkpoint_every) == 0 or self.epoch in (num_epochs, stop_at)
                        or out_of_time):
                    self.save_checkpoints(metrics)
                self.print(self._epoch_line(metrics) + " | " + _eta(
                    time.monotonic() - loop_started, self.epoch - first_epoch,
                    min(num_epochs, stop_at) - self.epoch))
                if out_of_time and self.epoch < min(num_epochs, stop_at):
                    self.print(f"training.max_wall_s={float(max_wall):g} reached after epoch "
                               f"{self.epoch - 1}: leaving with a checkpoint (the learning-rate "
                               f"schedule was planned for {num_epochs} epochs)")
                    self.stopped_early = f"max_wall_s after {self.epoch} of {num_epochs} epochs"
                    break
        finally:
            self._json.close()
        summary = self.summary(metrics, time.monotonic() - started)
        if self._wandb is not None:
            self._wandb.finish()
        return summary

    def _due(self, every) -> bool:
        return bool(every) and (self.epoch + 1) % int(every) == 0

    def _last_epoch(self) -> bool:
        return self.epoch + 1 == int(self.cfg.training.num_epochs)

    @staticmethod
    def _epoch_line(m: Mapping) -> str:
        parts = [f"epoch {m['epoch']}", f"step {m['global_step']}"]
        parts += [f"{k} {v:.4g}" for k, v in m.items()
                  if isinstance(v, float) and k not in ("epoch", "global_step")]
        return " | ".join(parts)

    def write_summary_figure(self) -> None:
        """``summary.png`` and ``report.html`` from ``logs.jsonl``; a report that cannot be drawn
        never fails the run (the checkpoints and logs are already written): one warning line."""
        from .training_report import write_training_report

        try:
            policy = str(self.cfg.policy._target_).rsplit(".", 1)[-1]
            paths = write_training_report(self.output_dir, title=f"{self.output_dir.name} ({policy})")
            self.print(f"training curves: {paths['summary_png']}, report: {paths['report_html']}")
        except Exception as e:  # noqa: BLE001 - reported, never fatal
            self.print(f"warning: summary.png / report.html not written ({type(e).__name__}: {e}); "
                       f"rebuild them with python -m diffusion_policy.workspace.training_report "
                       f"{self.output_dir}")

    def summary(self, last_metrics: Mapping, wall_s: float) -> dict:
        best = self.topk.best

        def rel(path) -> str:  # the run folder stays valid where it is moved or copied
            return os.path.relpath(path, self.output_dir)

        summary = {
            "epochs": self.epoch, "global_step": self.global_step,
            "wall_time_s": round(wall_s, 2),
            "stopped_early": self.stopped_early,
            "last_metrics": json_safe({k: v for k, v in last_metrics.items()
                                       if isinstance(v, (int, float, str))}),
            "latest_checkpoint": rel(self.checkpoint_dir / self.LATEST),
            "best_checkpoint": rel(best["path"]) if best else None,
            "best_" + metric_slug(self.topk.monitor_key): best["value"] if best else None,
        }
        if self.is_main_process:
            atomic_write_bytes(self.output_dir / "summary.json",
                               (json.dumps(summary, indent=2) + "\n").encode())
            self.write_summary_figure()
            print(f"training summary (paths relative to {self.output_dir}):\n"
                  + json.dumps(summary, indent=2), file=sys.stdout, flush=True)
        return summary
