"""Image crop used as augmentation: random crop in training, centre crop in evaluation."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from diffpour.common import batch_shard


class CropRandomizer(nn.Module):
    """Crop ``(B, C, H, W)`` images to ``crop_shape`` = (h, w).

    In ``train()`` mode every image gets its own uniformly random offset (drawn from the
    global torch RNG, so ``torch.manual_seed`` reproduces it); in ``eval()`` mode, or with
    ``random=False``, the crop is centred. Random offsets are drawn on the CPU so the same
    seed gives the same crops on every device.
    """

    def __init__(self, crop_shape: Sequence[int], random: bool = True):
        super().__init__()
        if len(crop_shape) != 2 or min(crop_shape) < 1:
            raise ValueError(f"crop_shape must be (height, width) > 0, found {crop_shape}")
        self.crop_h, self.crop_w = (int(v) for v in crop_shape)
        self.random = random

    def extra_repr(self) -> str:
        return f"crop_shape=({self.crop_h}, {self.crop_w}), random={self.random}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        if h < self.crop_h or w < self.crop_w:
            raise ValueError(f"cannot crop {self.crop_h}x{self.crop_w} from images of {h}x{w}")
        if not (self.training and self.random):
            top, left = (h - self.crop_h) // 2, (w - self.crop_w) // 2
            return x[:, :, top : top + self.crop_h, left : left + self.crop_w]
        # batch_shard: a data-parallel rank draws the offsets of its rows of the global batch.
        tops = batch_shard.randint(0, h - self.crop_h + 1, (b,)).to(x.device)
        lefts = batch_shard.randint(0, w - self.crop_w + 1, (b,)).to(x.device)
        rows = tops[:, None] + torch.arange(self.crop_h, device=x.device)  # (B, h)
        cols = lefts[:, None] + torch.arange(self.crop_w, device=x.device)  # (B, w)
        batch = torch.arange(b, device=x.device)[:, None, None]
        # Advanced indexing puts the indexed dims first: (B, h, w, C) -> (B, C, h, w).
        crops = x.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]]
        return crops.permute(0, 3, 1, 2).contiguous()
