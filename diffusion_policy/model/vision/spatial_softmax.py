"""Spatial softmax keypoints (Levine et al.; robomimic's pooling), written directly in torch."""
from __future__ import annotations

import torch
import torch.nn as nn


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) feature map -> (N, 2K) expected (x, y) image coordinates of K learned keypoints.

    A 1x1 convolution proposes K heat maps; a softmax over the H x W positions turns each into a
    distribution whose mean position in [-1, 1]^2 is the keypoint.
    """

    def __init__(self, in_channels: int, height: int, width: int, num_keypoints: int = 32,
                 temperature: float = 1.0):
        super().__init__()
        self.num_keypoints = int(num_keypoints)
        self.keypoint_conv = nn.Conv2d(in_channels, self.num_keypoints, kernel_size=1)
        self.temperature = float(temperature)
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, height), torch.linspace(-1.0, 1.0, width),
                                indexing="ij")
        # (H*W, 2): column 0 is x, column 1 is y
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1),
                             persistent=False)

    @property
    def out_dim(self) -> int:
        return 2 * self.num_keypoints

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        heat = self.keypoint_conv(feature).flatten(2)  # (N, K, H*W)
        attention = torch.softmax(heat / self.temperature, dim=-1)
        keypoints = attention @ self.grid  # (N, K, 2)
        return keypoints.flatten(1)
