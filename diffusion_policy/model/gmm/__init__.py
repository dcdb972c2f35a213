"""Gaussian-mixture action heads (robomimic's BC-RNN-GMM recipe)."""
from diffusion_policy.model.gmm.rnn_gmm import GMMHead, RNNGMM

__all__ = ["GMMHead", "RNNGMM"]
