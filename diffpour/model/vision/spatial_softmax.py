"""Spatial-softmax keypoint head: feature map -> expected (x, y) of learned keypoints."""

import torch
import torch.nn.functional as F
from torch import nn


class SpatialSoftmax(nn.Module):
    """``(B, C, H, W) -> (B, 2 * num_keypoints)`` (then a linear layer of the same width).

    A 1x1 convolution makes one attention map per keypoint; a softmax over the H*W
    positions (divided by ``temperature``) gives a distribution whose expected position in
    [-1, 1] x [-1, 1] is the keypoint. Features are ordered (x_0, y_0, x_1, y_1, ...). As in
    robomimic's visual core, a final ``Linear(2K, 2K)`` lets the network mix keypoints.
    """

    def __init__(
        self,
        in_channels: int,
        num_keypoints: int = 32,
        temperature: float = 1.0,
        learnable_temperature: bool = False,
    ):
        super().__init__()
        if num_keypoints < 1:
            raise ValueError(f"num_keypoints must be >= 1, found {num_keypoints}")
        self.num_keypoints = num_keypoints
        self.keypoint_conv = nn.Conv2d(in_channels, num_keypoints, kernel_size=1)
        temperature_t = torch.tensor(float(temperature))
        if learnable_temperature:
            self.temperature = nn.Parameter(temperature_t)
        else:
            self.register_buffer("temperature", temperature_t)
        self.output_dim = 2 * num_keypoints
        self.projection = nn.Linear(self.output_dim, self.output_dim)

    def keypoints(self, feature_map: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, K, 2) expected x, y in [-1, 1]."""
        maps = self.keypoint_conv(feature_map)
        b, k, h, w = maps.shape
        attention = F.softmax(maps.reshape(b, k, h * w) / self.temperature, dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        positions = torch.stack((grid_x.reshape(-1), grid_y.reshape(-1)), dim=-1)  # (HW, 2)
        return attention @ positions

    def forward(self, feature_map: torch.Tensor) -> torch.Tensor:
        return self.projection(self.keypoints(feature_map).flatten(1))
