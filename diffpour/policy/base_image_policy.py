"""Interface every image-conditioned policy offers to workspaces, runners and servers."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from diffpour.model.common.normalizer import LinearNormalizer


class BaseImagePolicy(nn.Module):
    """``predict_action(obs_dict) -> {"action": (B, Ta, Da), ...}`` in robot units.

    ``obs_dict`` maps the shape_meta observation keys to (B, To, *shape) tensors.
    """

    def predict_action(self, obs_dict: Mapping[str, torch.Tensor], **kwargs):
        raise NotImplementedError(f"{type(self).__name__} does not implement predict_action")

    def compute_loss(self, batch: Mapping) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} does not implement compute_loss")

    def set_normalizer(self, normalizer: LinearNormalizer) -> None:
        raise NotImplementedError(f"{type(self).__name__} does not implement set_normalizer")

    def reset(self) -> None:
        """Clear per-episode state (none for stateless policies)."""

    @property
    def device(self) -> torch.device:
        return next(iter(self.parameters())).device

    @property
    def dtype(self) -> torch.dtype:
        return next(iter(self.parameters())).dtype
