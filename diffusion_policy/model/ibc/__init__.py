"""Implicit BC: energy MLP over observation features and an action sequence, and its DFO sampler."""
from diffusion_policy.model.ibc.energy_mlp import EnergyMLP
from diffusion_policy.model.ibc.dfo import DFOConfig, derivative_free_optimize

__all__ = ["EnergyMLP", "DFOConfig", "derivative_free_optimize"]
