"""Energy MLP of implicit BC (Florence et al.): score (observation, action sequence) pairs.

Returns logits = -energy (higher is better), as the InfoNCE loss and the sampler consume them.
The first layer is a linear map of [obs, action]; it is split into an observation part computed
once per observation and an action part computed per candidate (same function, far cheaper when
one observation scores hundreds of candidate actions).
"""
from __future__ import annotations

import torch
import torch.nn as nn


class EnergyMLP(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int = 1024, n_hidden_layers: int = 4,
                 dropout: float = 0.1):
        super().__init__()
        if n_hidden_layers < 1:
            raise ValueError(f"EnergyMLP needs n_hidden_layers >= 1, got {n_hidden_layers}")
        self.obs_in = nn.Linear(obs_dim, hidden_dim)
        self.action_in = nn.Linear(action_dim, hidden_dim, bias=False)
        self.drop_in = nn.Dropout(dropout)
        layers = []
        for _ in range(n_hidden_layers - 1):
            layers += [nn.Linear(hidden_dim, hidden_dim), nn.ReLU(), nn.Dropout(dropout)]
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(hidden_dim, 1)

    def obs_embedding(self, obs_feature: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) -> (B, hidden): the observation's share of the first layer."""
        return self.obs_in(obs_feature)

    def logits_from_embedding(self, obs_emb: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B, hidden), (B, N, action_dim) -> (B, N) logits."""
        h = self.drop_in(torch.relu(obs_emb[:, None, :] + self.action_in(actions)))
        return self.out(self.hidden(h)).squeeze(-1)

    def logits_concat(self, obs_feature: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Same function as :meth:`forward`, computed as one linear layer over the concatenated
        [obs, action] of every candidate (the plain formulation, kept as reference)."""
        n = actions.shape[1]
        x = torch.cat([obs_feature[:, None, :].expand(-1, n, -1), actions], dim=-1)
        weight = torch.cat([self.obs_in.weight, self.action_in.weight], dim=1)
        h = self.drop_in(torch.relu(nn.functional.linear(x, weight, self.obs_in.bias)))
        return self.out(self.hidden(h)).squeeze(-1)

    def forward(self, obs_feature: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.logits_from_embedding(self.obs_embedding(obs_feature), actions)
