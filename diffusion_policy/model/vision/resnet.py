"""ResNet-18 convolutional trunk with GroupNorm, built from torchvision with no pretrained weights.

Never downloads anything: ``weights=None`` always. BatchNorm is replaced everywhere because batch
statistics break under EMA and when one trunk sees several cameras with different statistics.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torchvision

from diffusion_policy.model.common.packed_conv import ConvRunner, run_conv


def replace_batchnorm_with_groupnorm(module: nn.Module, channels_per_group: int = 16) -> nn.Module:
    """Replace every ``BatchNorm2d`` in ``module`` (in place) by ``GroupNorm(C // 16, C)``."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d):
            c = child.num_features
            setattr(module, name, nn.GroupNorm(max(1, c // channels_per_group), c))
        else:
            replace_batchnorm_with_groupnorm(child, channels_per_group)
    return module


def resnet18_trunk(group_norm: bool = True) -> nn.Sequential:
    """torchvision ResNet-18 without its average pool and classifier: (N, 3, H, W) -> (N, 512, H/32, W/32)."""
    net = torchvision.models.resnet18(weights=None)
    trunk = nn.Sequential(*list(net.children())[:-2])
    if group_norm:
        replace_batchnorm_with_groupnorm(trunk)
    return trunk


def run_trunk(trunk: nn.Sequential, x: torch.Tensor, conv: ConvRunner = run_conv) -> torch.Tensor:
    """``trunk(x)`` with every convolution run by ``conv(module, x)`` (torchvision's BasicBlock math)."""
    if conv is run_conv:
        return trunk(x)
    conv1, norm1, relu, pool, *layers = trunk
    x = pool(relu(norm1(conv(conv1, x))))
    for layer in layers:
        for block in layer:
            out = block.relu(block.bn1(conv(block.conv1, x)))
            out = block.bn2(conv(block.conv2, out))
            if block.downsample is not None:
                down_conv, down_norm = block.downsample
                x = down_norm(conv(down_conv, x))
            x = block.relu(out + x)
    return x
