"""Exponential moving average of a model's weights with the warm-up decay of diffusion_policy.

decay(step) = clamp(1 - (1 + step / inv_gamma) ** -power, min_value, max_value), 0 for the first
update. Parameters that do not train (frozen ones, buffers such as normalizer statistics) are
copied, not averaged. ``state_dict`` holds the step counter and decay; the weights live in
``averaged_model`` (load them with ``averaged_model.load_state_dict``).
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn


class EMAModel:
    def __init__(self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0,
                 min_value: float = 0.0, max_value: float = 0.9999, update_after_step: int = 0):
        self.averaged_model = copy.deepcopy(model).eval()
        self.averaged_model.requires_grad_(False)
        self.power = float(power)
        self.inv_gamma = float(inv_gamma)
        self.min_value = float(min_value)
        self.max_value = float(max_value)
        self.update_after_step = int(update_after_step)
        self.optimization_step = 0
        self.decay = 0.0

    def get_decay(self, optimization_step: int) -> float:
        step = max(0, optimization_step - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """Fold ``model``'s current weights into the average (call after each optimizer step)."""
        self.decay = self.get_decay(self.optimization_step)
        ema_params = dict(self.averaged_model.named_parameters())
        averaged, targets = [], []
        for name, param in model.named_parameters():
            ema_param = ema_params.get(name)
            if ema_param is None:
                raise KeyError(f"EMA has no parameter {name!r}: build EMAModel after set_normalizer "
                               f"and after every submodule of the policy exists")
            if param.requires_grad:
                averaged.append(ema_param)
                targets.append(param.detach().to(ema_param.dtype))
            else:
                ema_param.copy_(param)
        if averaged:
            torch._foreach_lerp_(averaged, targets, 1.0 - self.decay)
        ema_buffers = dict(self.averaged_model.named_buffers())
        for name, buf in model.named_buffers():
            if name in ema_buffers:
                ema_buffers[name].copy_(buf)
        self.optimization_step += 1

    def state_dict(self) -> dict:
        """The step counter and current decay (JSON-ready scalars). The averaged weights are
        ``averaged_model.state_dict()``; checkpoints store them as tensors beside the model's."""
        return {"optimization_step": self.optimization_step, "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        if "optimization_step" not in state:
            raise KeyError("EMA state lacks 'optimization_step'; it was not written by EMAModel.state_dict")
        self.optimization_step = int(state["optimization_step"])
        self.decay = float(state.get("decay", self.get_decay(self.optimization_step)))
