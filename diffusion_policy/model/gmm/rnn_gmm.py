"""LSTM + Gaussian mixture over actions (robomimic BC-RNN-GMM), built on ``torch.distributions``.

Means pass through tanh (actions are normalized to [-1, 1]); std = softplus(.) + min_std. In
eval with ``low_noise_eval`` every component's std is ``min_std``, so sampling picks a mode and
returns (nearly) its mean, as robomimic does in rollouts.
"""
from __future__ import annotations

import torch
import torch.distributions as D
import torch.nn as nn
import torch.nn.functional as F


class GMMHead(nn.Module):
    def __init__(self, in_dim: int, action_dim: int, num_modes: int = 5, min_std: float = 1e-4,
                 low_noise_eval: bool = True, tanh_means: bool = True):
        super().__init__()
        self.action_dim, self.num_modes = int(action_dim), int(num_modes)
        self.min_std = float(min_std)
        self.low_noise_eval = bool(low_noise_eval)
        self.tanh_means = bool(tanh_means)
        self.mean = nn.Linear(in_dim, self.num_modes * self.action_dim)
        self.scale = nn.Linear(in_dim, self.num_modes * self.action_dim)
        self.logits = nn.Linear(in_dim, self.num_modes)

    def forward(self, h: torch.Tensor) -> D.Distribution:
        """(..., in_dim) -> mixture over (..., action_dim)."""
        shape = (*h.shape[:-1], self.num_modes, self.action_dim)
        means = self.mean(h).reshape(shape)
        if self.tanh_means:
            means = torch.tanh(means)
        if self.low_noise_eval and not self.training:
            scales = torch.full_like(means, self.min_std)
        else:
            scales = F.softplus(self.scale(h).reshape(shape)) + self.min_std
        components = D.Independent(D.Normal(means, scales), 1)
        return D.MixtureSameFamily(D.Categorical(logits=self.logits(h)), components)


class RNNGMM(nn.Module):
    """(B, T, feature_dim) features + optional (h, c) -> mixture per step, new (h, c)."""

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 1000, num_layers: int = 2,
                 num_modes: int = 5, min_std: float = 1e-4, low_noise_eval: bool = True,
                 tanh_means: bool = True):
        super().__init__()
        self.lstm = nn.LSTM(feature_dim, hidden_dim, num_layers=num_layers, batch_first=True)
        self.head = GMMHead(hidden_dim, action_dim, num_modes, min_std, low_noise_eval, tanh_means)

    def forward(self, features: torch.Tensor, state=None):
        out, state = self.lstm(features, state)
        return self.head(out), state
