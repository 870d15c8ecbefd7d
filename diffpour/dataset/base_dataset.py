"""Interface every image dataset of a task offers to the training workspace."""

from __future__ import annotations

import torch
from torch.utils.data import Dataset

from diffpour.model.common.normalizer import LinearNormalizer


class BaseImageDataset(Dataset):
    """Windows of observations and actions.

    ``__getitem__`` returns ``{"obs": {key: Tensor}, "action": Tensor}`` with rgb
    observations (n_obs_steps, C, H, W) float in [0, 1], low-dim observations
    (n_obs_steps, D) and actions (horizon, action_dim).
    """

    def get_validation_dataset(self) -> BaseImageDataset:
        """The held-out episodes as a dataset of the same kind (may be empty)."""
        raise NotImplementedError

    def get_normalizer(self, **kwargs) -> LinearNormalizer:
        raise NotImplementedError

    def get_all_actions(self) -> torch.Tensor:
        raise NotImplementedError

    def __len__(self) -> int:
        return 0

    def __getitem__(self, idx: int) -> dict:
        raise NotImplementedError
