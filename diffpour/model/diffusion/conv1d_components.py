"""Temporal (1-D) convolution building blocks of the conditional UNet."""

from torch import nn


class Conv1dBlock(nn.Module):
    """Conv1d (same length) -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8):
        if out_channels % n_groups:
            raise ValueError(
                f"Conv1dBlock: out_channels ({out_channels}) must be divisible by "
                f"n_groups ({n_groups})"
            )
        super().__init__()
        # Indices 0..2 inside ``block`` keep state-dict names familiar to diffusion_policy users.
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x):
        return self.block(x)


class Downsample1d(nn.Module):
    """Halve the temporal length with a strided convolution."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, kernel_size=3, stride=2, padding=1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    """Double the temporal length with a transposed convolution."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, kernel_size=4, stride=2, padding=1)

    def forward(self, x):
        return self.conv(x)
