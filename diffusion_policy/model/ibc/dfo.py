"""Derivative-free optimization for implicit BC: iterated softmax -> resample -> perturb.

Covers the two published variants by configuration:
- diffusion_policy: ``pred_n_iter=5`` energy evaluations, constant noise 0.03, no clipping, final
  action drawn from the last softmax (``final="sample"``);
- the ibc repos: noise 0.33 halved after each resampling (``noise_schedule="shrink"``), samples
  clipped to the action box, final ``argmax`` (``pred_n_iter=4``: 3 resamplings + final scoring).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

NOISE_SCHEDULES = ("constant", "shrink")
FINAL_SELECTIONS = ("sample", "argmax")


@dataclass
class DFOConfig:
    n_samples: int = 1024
    n_iter: int = 5  # energy evaluations; n_iter - 1 resample/perturb rounds
    noise_schedule: str = "constant"
    noise_scale: float = 0.03  # initial noise std (normalized action units)
    noise_shrink: float = 0.5  # factor per round for the "shrink" schedule
    clip: bool = False  # clip perturbed samples to the action box
    final: str = "sample"
    temperature: float = 1.0

    def __post_init__(self):
        if self.noise_schedule not in NOISE_SCHEDULES:
            raise ValueError(f"noise_schedule must be one of {NOISE_SCHEDULES}, got {self.noise_schedule!r}")
        if self.final not in FINAL_SELECTIONS:
            raise ValueError(f"final must be one of {FINAL_SELECTIONS}, got {self.final!r}")
        if self.n_iter < 1 or self.n_samples < 1:
            raise ValueError(f"DFO needs n_iter >= 1 and n_samples >= 1, got {self.n_iter}, {self.n_samples}")


def derivative_free_optimize(score: Callable[[torch.Tensor], torch.Tensor], batch_size: int,
                             low: torch.Tensor, high: torch.Tensor, cfg: DFOConfig,
                             generator: torch.Generator | None = None) -> torch.Tensor:
    """Maximize ``score(samples (B, N, D)) -> logits (B, N)`` over the box [low, high]^D -> (B, D)."""
    dim = low.shape[-1]
    u = torch.rand(batch_size, cfg.n_samples, dim, device=low.device, dtype=low.dtype, generator=generator)
    samples = low + (high - low) * u
    rows = torch.arange(batch_size, device=low.device)[:, None]
    noise = cfg.noise_scale
    logits = score(samples)
    for _ in range(cfg.n_iter - 1):
        prob = torch.softmax(logits / cfg.temperature, dim=-1)
        idx = torch.multinomial(prob, cfg.n_samples, replacement=True, generator=generator)
        samples = samples[rows, idx]
        samples = samples + noise * torch.randn(samples.shape, device=samples.device, dtype=samples.dtype,
                                                generator=generator)
        if cfg.clip:
            samples = torch.maximum(torch.minimum(samples, high), low)
        if cfg.noise_schedule == "shrink":
            noise *= cfg.noise_shrink
        logits = score(samples)
    if cfg.final == "argmax":
        best = logits.argmax(dim=-1, keepdim=True)
    else:
        best = torch.multinomial(torch.softmax(logits / cfg.temperature, dim=-1), 1, generator=generator)
    return samples[rows, best].squeeze(1)
