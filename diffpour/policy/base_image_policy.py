"""Interface every image-conditioned policy offers to workspaces, runners and servers."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from diffpour.model.common.normalizer import LinearNormalizer


class BaseImagePolicy(nn.Module):
    """``predict_action(obs_dict) -> {"action": (B, Ta, Da), ...}`` in robot units.

    ``obs_dict`` maps the shape_meta observation keys to (B, To, *shape) tensors.

    ``obs_adapter``: the :class:`~diffpour.dataset.obs_adapter.ObservationAdapter` its
    observations are built with, set by the training workspace and by loading a checkpoint
    (None for a policy built on its own); rollouts and the policy server build their
    observations with it.
    """

    obs_adapter = None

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
