"""Sinusoidal embedding of the diffusion step (as in the Transformer / DDPM papers)."""

import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Map a batch of (possibly fractional) steps ``(B,)`` to ``(B, dim)`` features.

    The first half of the features are sines, the second half cosines, over
    frequencies spaced geometrically from 1 down to 1/10000.
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"SinusoidalPosEmb dim must be even and >= 4, found {dim}")
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        log_step = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=torch.float32) * -log_step)
        angles = x.to(torch.float32)[:, None] * freqs[None, :]
        return torch.cat((angles.sin(), angles.cos()), dim=-1)
