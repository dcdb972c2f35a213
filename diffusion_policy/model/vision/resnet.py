"""ResNet-18 convolutional trunk with GroupNorm, built from torchvision with no pretrained weights.

Never downloads anything: ``weights=None`` always. BatchNorm is replaced everywhere because batch
statistics break under EMA and when one trunk sees several cameras with different statistics.
"""
from __future__ import annotations

import torch.nn as nn
import torchvision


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

