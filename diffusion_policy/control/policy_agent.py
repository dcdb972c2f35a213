"""PolicyAgent: any learned Policy (diffusion, IBC, LSTM-GMM) as a PickAgent for the hybrid controller.

Converts a cell observation with the same ``obs_to_torch`` the dataset uses, runs
``predict_action`` under ``torch.inference_mode()`` and hands back the binarized action chunk as
numpy. It never steps a cell and never changes the policy's weights.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from diffusion_policy.action import ACTION_DIM, binarize_action


def _policy_device(policy) -> torch.device:
    if isinstance(policy, torch.nn.Module):
        for t in list(policy.parameters()) + list(policy.buffers()):
            return t.device
    return torch.device("cpu")


class PolicyAgent:
    """Adapts ``policy.predict_action`` to ``PickAgent.act(obs) -> (N, 5)`` (jaw bits 0/1).

    ``shape_meta`` is the task's (defaults to ``policy.shape_meta``); ``device`` defaults to where
    the policy's weights are; ``n_obs_steps`` (defaults to ``policy.n_obs_steps`` when it has one)
    keeps only the last frames of a longer observation.
    """

    def __init__(self, policy, shape_meta: Mapping[str, Any] | None = None,
                 device: str | torch.device | None = None, n_obs_steps: int | None = None):
        from diffusion_policy.common.obs import obs_to_torch

        self._obs_to_torch = obs_to_torch
        self.policy = policy
        self.shape_meta = shape_meta if shape_meta is not None else getattr(policy, "shape_meta",
                                                                            None)
        if self.shape_meta is None:
            raise ValueError("PolicyAgent needs a shape_meta: pass the task's shape_meta or use a "
                             "policy that carries one (policy.shape_meta)")
        self.device = torch.device(device) if device is not None else _policy_device(policy)
        self.n_obs_steps = n_obs_steps if n_obs_steps is not None else getattr(
            policy, "n_obs_steps", None)
        if hasattr(policy, "eval"):
            policy.eval()

    def reset(self) -> None:
        self.policy.reset()

    def _check_frames(self, obs: Mapping[str, np.ndarray]) -> None:
        if self.n_obs_steps is None:
            return
        for k in self.shape_meta["obs"]:
            if k in obs and np.shape(obs[k])[0] < self.n_obs_steps:
                raise ValueError(f"observation {k!r} has {np.shape(obs[k])[0]} frames, the policy "
                                 f"needs n_obs_steps={self.n_obs_steps}; set the cell's n_obs_steps")

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        self._check_frames(obs)
        batch = self._obs_to_torch(obs, self.shape_meta, self.device, self.n_obs_steps)
        with torch.inference_mode():
            result = self.policy.predict_action(batch)
        action = result["action"]
        if action.ndim != 3 or action.shape[0] != 1 or action.shape[-1] != ACTION_DIM:
            raise ValueError(f"policy.predict_action returned action of shape "
                             f"{tuple(action.shape)}; expected (1, n_action_steps, {ACTION_DIM})")
        chunk = action[0].detach().to("cpu", torch.float64).numpy()
        # The protocol says jaws are already bits; thresholding again at 0.5 is a no-op on bits
        # and keeps a policy that returns probabilities from commanding half-open jaws.
        return binarize_action(chunk, "prob")
