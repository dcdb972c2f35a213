"""The policy protocol every ChicGrasp policy implements (diffusion, IBC, LSTM-GMM).

Shared by the training workspace and the eval scripts; no policy-specific branches above it.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class Policy(Protocol):
    """``predict_action(obs)`` takes ``{key: (B, n_obs_steps, ...)}`` float tensors (images
    C x H x W in [0, 1]... as produced by the dataset) and returns ``{"action": (B, n_action_steps,
    5), "action_pred": (B, horizon, 5)}`` in world units; ``action``'s jaw dims are binarized,
    ``action_pred`` keeps the raw values."""

    def set_normalizer(self, normalizer) -> None: ...

    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict]: ...

    def predict_action(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]: ...

    def reset(self) -> None: ...
