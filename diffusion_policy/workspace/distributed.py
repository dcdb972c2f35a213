"""Data-parallel training (DDP through accelerate) and mixed precision for the one workspace.

``make_workspace`` returns the plain :class:`TrainWorkspace` for a single full-precision process
and :class:`DistributedTrainWorkspace` under ``accelerate launch`` / ``torchrun`` or with
``training.mixed_precision`` set. The distributed class only overrides the workspace's hooks
(normalizer fit, dataloaders, forward/backward, gradient clipping, validation, checkpoint state);
it never carries a second training loop. Semantics:

- the global batch is ``dataloader.batch_size``: every optimizer step sees that many samples split
  over the processes (accelerate's ``split_batches``), so N processes solve the same optimization
  problem as one;
- the normalizer is fitted once, on rank 0, and broadcast;
- rank 0 alone validates, rolls out, logs and writes checkpoints, from the unwrapped model/EMA;
- checkpoints keep every rank's RNG state, so a resume with the same process count is exact.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import os
from typing import Mapping, Sequence

import torch
from omegaconf import DictConfig

from diffusion_policy.common.checkpoint import (capture_rng_state, read_checkpoint)
from diffusion_policy.workspace.train_workspace import (TrainingConfigError, TrainWorkspace,
                                                        seed_everything)

MIXED_PRECISION = ("no", "bf16", "fp16")
DEFAULT_TIMEOUT_S = 1800


# ---------------------------------------------------------------------------------------------
# Launch environment (read before Hydra composes anything)

def launcher_world_size(environ: Mapping[str, str] = os.environ) -> int:
    """Processes started by torchrun / accelerate launch (1 when run directly)."""
    return int(environ.get("WORLD_SIZE", "1") or 1)


def launcher_rank(environ: Mapping[str, str] = os.environ) -> int:
    return int(environ.get("RANK", "0") or 0)


class LaunchError(ValueError):
    """A distributed launch that cannot work as given (one line with the fix)."""


def prepare_launch_args(argv: Sequence[str], environ: Mapping[str, str] = os.environ) -> list[str]:
    """Check and adapt train.py's command-line overrides for a distributed launch.

    Every rank must write into one run dir, and Hydra would otherwise stamp a directory per
    process from its own clock: under a launcher an explicit ``hydra.run.dir=...`` is required.
    Ranks other than 0 skip Hydra's ``.hydra/`` copy and log file, so rank 0 is the only writer.
    Returns the arguments to hand to Hydra (unchanged for a single process).
    """
    args = list(argv)
    world = launcher_world_size(environ)
    if world <= 1:
        return args
    if any(a in ("-m", "--multirun") for a in args):
        raise LaunchError(f"train.py was started as {world} processes (WORLD_SIZE={world}) with "
                          f"--multirun; sweep with single-process jobs (hydra/launcher=...) or "
                          f"launch one distributed run per command")
    if not any(a.startswith("hydra.run.dir=") for a in args):
        raise LaunchError(f"train.py was started as {world} processes (WORLD_SIZE={world}): all "
                          f"ranks must share one run dir; add hydra.run.dir=data/outputs/<run "
                          f"name> to the command line (the same on every rank)")
    run_dir = next(a for a in args if a.startswith("hydra.run.dir="))
    if "${now:" in run_dir:
        raise LaunchError(f"{run_dir}: each rank would read its own clock; give every rank the "
                          f"same literal dir, e.g. hydra.run.dir=data/outputs/$(date "
                          f"+%Y.%m.%d/%H.%M.%S)_<name>")
    if launcher_rank(environ) > 0:
        if not any(a.startswith("hydra.output_subdir=") for a in args):
            args.append("hydra.output_subdir=null")
        if not any(a.startswith("hydra/job_logging=") for a in args):
            args.append("hydra/job_logging=none")
    return args


def mixed_precision_of(cfg: DictConfig) -> str:
    value = cfg.training.get("mixed_precision", "no")
    if value is False or value is None:  # YAML reads a bare `no` as false
        value = "no"
    value = str(value)
    if value not in MIXED_PRECISION:
        raise TrainingConfigError(f"training.mixed_precision={value!r}; use one of "
                                  f"{'|'.join(MIXED_PRECISION)}")
    return value


def make_workspace(cfg: DictConfig, output_dir) -> TrainWorkspace:
    """The workspace this launch needs: plain for one process in fp32, else the accelerated one."""
    if launcher_world_size() > 1 or mixed_precision_of(cfg) != "no":
        return DistributedTrainWorkspace(cfg, output_dir)
    return TrainWorkspace(cfg, output_dir)


# ---------------------------------------------------------------------------------------------

class LossModule(torch.nn.Module):
    """``forward(batch) -> policy.compute_loss(batch)``: DDP synchronizes gradients only for calls
    through a wrapped module's ``forward``, and the policies train through ``compute_loss``."""

    def __init__(self, policy: torch.nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch):
        return self.policy.compute_loss(batch)


class DistributedTrainWorkspace(TrainWorkspace):
    """:class:`TrainWorkspace` under accelerate: DDP over the launcher's processes, AMP on CUDA."""

    def __init__(self, cfg: DictConfig, output_dir):
        super().__init__(cfg, output_dir)
        from accelerate import Accelerator
        from accelerate.utils import (DataLoaderConfiguration, DistributedDataParallelKwargs,
                                      InitProcessGroupKwargs)

        t = cfg.training
        self.mixed_precision = mixed_precision_of(cfg)
        if self.mixed_precision != "no" and self.device.type != "cuda":
            raise TrainingConfigError(
                f"training.mixed_precision={self.mixed_precision} needs a CUDA device but this run "
                f"trains on {self.device.type}; use training.mixed_precision=no (CPU autocast is "
                f"slower than fp32 for these models)")
        timeout_s = int(t.get("ddp_timeout_s") or DEFAULT_TIMEOUT_S)
        self.accelerator = Accelerator(
            cpu=self.device.type == "cpu", mixed_precision=self.mixed_precision,
            dataloader_config=DataLoaderConfiguration(split_batches=True),
            kwargs_handlers=[
                InitProcessGroupKwargs(timeout=_dt.timedelta(seconds=timeout_s)),
                DistributedDataParallelKwargs(
                    find_unused_parameters=bool(t.get("ddp_find_unused_parameters", False)))])
        self.device = self.accelerator.device
        self.rank = self.accelerator.process_index
        self.world_size = self.accelerator.num_processes
        self._loss_module = None
        self._rank_rng_states: list | None = None

    # ------------------------------------------------------------------ who does what
    @property
    def is_main_process(self) -> bool:
        return self.accelerator.is_main_process

    def fit_normalizer(self, dataset):
        """Fitted on rank 0 only, then sent to every rank (all ranks train with one normalizer)."""
        normalizer = dataset.get_normalizer() if self.is_main_process else None
        if self.world_size > 1:
            from accelerate.utils import broadcast_object_list

            normalizer = broadcast_object_list([normalizer], from_process=0)[0]
        return normalizer

    def build_dataloaders(self, dataset, val_dataset):
        batch = int(self.cfg.dataloader.batch_size)
        if batch % self.world_size != 0:
            raise TrainingConfigError(
                f"dataloader.batch_size={batch} is the global batch and must split evenly over "
                f"{self.world_size} processes; use a multiple of {self.world_size}")
        train, val = super().build_dataloaders(dataset, val_dataset)
        if self.world_size > 1 and not train.drop_last and len(dataset) % batch != 0:
            self.print(f"note: {len(dataset)} training windows are not a multiple of the global "
                       f"batch {batch}; each epoch's last step is completed with the epoch's "
                       f"first samples (dataloader.drop_last=true drops it instead)")
        # split_batches: one shuffled order on every rank (the shared generator is broadcast from
        # rank 0 at each epoch start), each rank takes its slice of every global batch
        train = self.accelerator.prepare_data_loader(train)
        self.print(f"data parallel: {self.world_size} process(es) "
                   f"({self.accelerator.distributed_type.value}), global batch {batch} = "
                   f"{self.world_size} x {batch // self.world_size}, gradient accumulation "
                   f"{int(self.cfg.training.gradient_accumulate_every)}, mixed precision "
                   f"{self.mixed_precision}")
        return train, (val if self.is_main_process else None)

    def build_optimizer(self, policy):
        optimizer = super().build_optimizer(policy)
        self._loss_module, optimizer = self.accelerator.prepare(LossModule(policy), optimizer)
        # Every rank built the same weights from one seed; from here on each rank draws its own
        # noise / augmentation (rank 0 keeps the single-process stream).
        if self.rank > 0:
            seed_everything(int(self.cfg.training.seed) + self.rank)
        return optimizer

    def build_env_runner(self):
        return super().build_env_runner() if self.is_main_process else None

    # ------------------------------------------------------------------ the step's hooks
    def forward_loss(self, batch, sync_gradients: bool = True):
        # DDP decides at forward time whether the following backward all-reduces; accumulation
        # micro-steps skip it and the last one reduces the accumulated gradients.
        ctx = (contextlib.nullcontext() if sync_gradients or self.world_size == 1
               else self.accelerator.no_sync(self._loss_module))
        with ctx:
            return self._loss_module(batch)

    def backward(self, loss: torch.Tensor) -> None:
        self.accelerator.backward(loss)

    def mean_over_processes(self, loss: torch.Tensor) -> float:
        """The global batch's loss: the mean of the ranks' equal-size slice means."""
        return float(self.accelerator.reduce(loss.detach().float(), reduction="mean"))

    def clip_grad_norm(self, max_norm: float) -> float:
        return float(self.accelerator.clip_grad_norm_(self.model.parameters(), max_norm))

    @torch.no_grad()
    def validate(self, val_loader) -> dict:
        return super().validate(val_loader) if self.is_main_process else {}

    @torch.no_grad()
    def rollout(self, env_runner) -> dict:
        return super().rollout(env_runner) if self.is_main_process else {}

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoints(self, metrics: Mapping) -> None:
        # a collective: every rank reaches it at the same epoch
        self._rank_rng_states = self._gather(capture_rng_state())
        super().save_checkpoints(metrics)

    def training_state(self, metrics: Mapping | None = None) -> dict:
        state = super().training_state(metrics)
        state["world_size"] = self.world_size
        state["rng_per_rank"] = self._rank_rng_states or [state["rng"]]
        scaler = getattr(self.accelerator, "scaler", None)
        if scaler is not None:
            state["grad_scaler"] = scaler.state_dict()
        return state

    def load_training_state(self, path) -> None:
        super().load_training_state(path)
        st = read_checkpoint(path, device="cpu").state
        per_rank = st.get("rng_per_rank")
        if per_rank and len(per_rank) == self.world_size:
            self._pending_rng = per_rank[self.rank]
        elif self.world_size > 1 or per_rank:
            # another process count: rank 0 continues the saved stream, the others start afresh
            self.print(f"note: {path} was written by {st.get('world_size', 1)} process(es), this "
                       f"run has {self.world_size}; ranks > 0 reseed their RNG (resume is not "
                       f"bit-exact)")
            if self.rank > 0:
                self._pending_rng = None
                seed_everything(int(self.cfg.training.seed) + self.rank + 1000 * self.epoch)
        scaler = getattr(self.accelerator, "scaler", None)
        if scaler is not None and st.get("grad_scaler"):
            scaler.load_state_dict(st["grad_scaler"])

    def _gather(self, obj) -> list:
        if self.world_size == 1:
            return [obj]
        out = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    # ------------------------------------------------------------------ run
    def run(self) -> dict:
        summary = super().run()
        self.accelerator.wait_for_everyone()
        self.accelerator.end_training()
        return summary
