"""Conditional 1-D temporal U-Net (FiLM) and the EMA of a model's weights."""
from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D
from diffusion_policy.model.diffusion.ema import EMAModel

__all__ = ["ConditionalUnet1D", "EMAModel"]
