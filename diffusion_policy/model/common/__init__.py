"""Pieces shared by the models: oneDNN prepacked convolutions for CPU inference."""
from diffusion_policy.model.common.packed_conv import PackedConv, PackedConvs, onednn_available

__all__ = ["PackedConv", "PackedConvs", "onednn_available"]
