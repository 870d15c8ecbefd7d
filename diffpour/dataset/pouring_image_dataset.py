"""Training windows from a ``kuka_pouring`` replay buffer (real or simulated demos)."""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np
import torch

from diffpour.common.config import to_plain
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.sampler import SequenceSampler, downsample_mask, get_val_mask
from diffpour.dataset.base_dataset import BaseImageDataset
from diffpour.dataset.derived_obs import derived_observation, is_derived
from diffpour.dataset.shape_meta import check_finite, parse_shape_meta, validate_against_shape_meta
from diffpour.force.gravity import check_torque_representation, tool_model, torque_observation
from diffpour.force.tool import parse_tools
from diffpour.model.common.action_representation import (
    STATE_KEY,
    check_action_representation,
    to_relative,
)
from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer

RGB_DTYPES = ("float32", "uint8")
_INV_255 = np.float32(1.0 / 255.0)


def frames_to_tensor(
    frames: np.ndarray, hw: tuple[int, int], dtype: str = "float32"
) -> torch.Tensor:
    """(K, H', W', C) uint8 -> (K, C, H, W) float32 in [0, 1] (or uint8 0..255 with
    ``dtype="uint8"``), resized when the stored size differs."""
    h, w = hw
    if frames.shape[1:3] != (h, w):
        shrink = frames.shape[1] > h or frames.shape[2] > w
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        frames = np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])
        if frames.ndim == 3:  # cv2 drops a single channel
            frames = frames[..., None]
    # numpy, single-threaded: torch's threaded copy only adds contention in loader workers.
    chw = np.ascontiguousarray(frames.transpose(0, 3, 1, 2))
    if dtype == "uint8":
        return torch.from_numpy(chw)
    out = np.empty(chw.shape, dtype=np.float32)
    np.multiply(chw, _INV_255, out=out)
    return torch.from_numpy(out)


class PouringImageDataset(BaseImageDataset):
    """Windows of ``horizon`` steps: the first ``n_obs_steps`` are observations, the whole
    window is the action target (not shifted by latency; the policy picks the chunk).

    Padding: ``pad_before = n_obs_steps - 1`` and ``pad_after = n_action_steps - 1 +
    n_latency_steps`` repeat an episode's first / last step.

    ``rgb_dtype="uint8"`` returns frames as uint8 (0..255) instead of float32 in [0, 1]:
    a batch of 64 x 3 cameras x 3 steps at 240x320 is 530 MB as float32 but 133 MB as
    uint8, and moving it from loader workers costs more than decoding it. The rgb fields
    of ``get_normalizer()`` map uint8 to [0, 1] on the batch's device, so a policy that
    normalizes its observations sees the same float images either way.

    ``action_representation="relative"``: samples still hold absolute actions (the policy
    converts), but ``get_normalizer()`` fits ``action`` on the relative chunks the policy
    trains on (see ``diffpour.model.common.action_representation``).

    ``tool``: the tool on each flange for the gravity model of the residual torque,
    ``{left: ..., right: ...}`` as in ``diffpour.force.tool`` (None: the simulator's grippers).
    """

    def __init__(
        self,
        dataset_path: str | os.PathLike,
        shape_meta: Mapping[str, Any],
        horizon: int = 8,
        n_obs_steps: int = 3,
        n_action_steps: int = 6,
        n_latency_steps: int = 0,
        seed: int = 42,
        val_ratio: float = 0.0,
        max_train_episodes: int | None = None,
        in_memory: bool = True,
        torque_representation: str = "raw",
        rgb_dtype: str = "float32",
        action_representation: str = "absolute",
        tool: Mapping[str, Any] | None = None,
    ):
        super().__init__()
        check_torque_representation(torque_representation, f"dataset {dataset_path}: ")
        self.tool = None if tool is None else parse_tools(tool, f"dataset {dataset_path}: tool")
        self.relative_dims = check_action_representation(
            action_representation, shape_meta, f"dataset {dataset_path}: "
        )
        if rgb_dtype not in RGB_DTYPES:
            raise ValueError(f"rgb_dtype must be one of {RGB_DTYPES}, found {rgb_dtype!r}")
        if n_obs_steps < 1 or n_obs_steps > horizon:
            raise ValueError(f"n_obs_steps must be in [1, horizon={horizon}], found {n_obs_steps}")
        self.dataset_path = str(dataset_path)
        self.shape_meta = to_plain(shape_meta)
        self.horizon = int(horizon)
        self.n_obs_steps = int(n_obs_steps)
        self.n_action_steps = int(n_action_steps)
        self.n_latency_steps = int(n_latency_steps)
        self.torque_representation = torque_representation
        self.action_representation = action_representation
        self.rgb_dtype = rgb_dtype
        self.seed = seed

        specs, self.action_shape = parse_shape_meta(self.shape_meta)
        self.rgb_keys = [s.key for s in specs if s.type == "rgb"]
        self.low_dim_keys = [s.key for s in specs if s.type == "low_dim"]
        self.rgb_hw = {s.key: (s.shape[1], s.shape[2]) for s in specs if s.type == "rgb"}

        on_disk = ReplayBuffer.open(self.dataset_path, mode="r")
        validate_against_shape_meta(on_disk, specs, self.action_shape, self.dataset_path)
        residual = torque_representation == "residual" and "joint_torque" in self.low_dim_keys
        derived = [k for k in self.low_dim_keys if is_derived(k) and k not in on_disk]
        stored = [k for k in self.low_dim_keys if k not in derived]
        keys = self.rgb_keys + stored + ["action"]
        if (residual or derived) and STATE_KEY not in keys:
            if STATE_KEY not in on_disk:
                raise ValueError(
                    f"dataset {self.dataset_path}: torque_representation='residual' needs "
                    f"'data/{STATE_KEY}' (joint positions), which the store lacks"
                )
            keys.append(STATE_KEY)
        if in_memory:
            self.replay_buffer = ReplayBuffer.copy_from_path(self.dataset_path, keys=keys)
        else:
            self.replay_buffer = on_disk
        self._low_dim = {k: np.asarray(self.replay_buffer[k][:]) for k in stored}
        self._low_dim["action"] = np.asarray(self.replay_buffer["action"][:])
        check_finite(self.replay_buffer, list(self._low_dim), self.dataset_path, self._low_dim)
        state = self._low_dim.get(STATE_KEY)
        if state is None and (residual or derived):
            state = np.asarray(self.replay_buffer[STATE_KEY][:])
        for key in derived:
            self._low_dim[key] = derived_observation(key, state)
        if residual:
            # tau_raw - tau_grav(q): what the held load and contacts add to the torque.
            self._low_dim["joint_torque"] = torque_observation(
                state, self._low_dim["joint_torque"], "residual", tool_model(self.tool)
            )

        n_episodes = self.replay_buffer.n_episodes
        if n_episodes == 0:
            raise ValueError(f"dataset {self.dataset_path} holds no episodes")
        self.val_mask = get_val_mask(n_episodes, val_ratio, seed)
        self.train_mask = downsample_mask(~self.val_mask, max_train_episodes, seed)
        self.sampler = self._make_sampler(self.train_mask)

    def _make_sampler(self, mask: np.ndarray) -> SequenceSampler:
        obs_keys = self.rgb_keys + self.low_dim_keys
        return SequenceSampler(
            self.replay_buffer,
            sequence_length=self.horizon,
            pad_before=self.n_obs_steps - 1,
            pad_after=self.n_action_steps - 1 + self.n_latency_steps,
            keys=obs_keys + ["action"],
            key_first_k={k: self.n_obs_steps for k in obs_keys},
            episode_mask=mask,
            arrays=self._low_dim,
        )

    # ------------------------------------------------------------------ splits / stats
    def get_validation_dataset(self) -> PouringImageDataset:
        val = copy.copy(self)
        val.train_mask = self.val_mask.copy()
        val.val_mask = np.zeros_like(self.val_mask)
        val.sampler = self._make_sampler(val.train_mask)
        return val

    def _training_rows(self) -> np.ndarray:
        ends = self.replay_buffer.episode_ends
        starts = np.concatenate([[0], ends[:-1]])
        idx = [np.arange(starts[e], ends[e]) for e in np.flatnonzero(self.train_mask)]
        return np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)

    def get_normalizer(self, mode: str = "limits", **kwargs) -> LinearNormalizer:
        """Low-dim obs and action fitted on this split's episodes; rgb keys identity."""
        rows = self._training_rows()
        data = {k: self._low_dim[k][rows] for k in self.low_dim_keys + ["action"]}
        if self.relative_dims:
            data["action"] = self._relative_action_chunks()
        normalizer = LinearNormalizer().fit(data, mode=mode, **kwargs)
        for key in self.rgb_keys:
            normalizer[key] = SingleFieldLinearNormalizer.create_identity()
        return normalizer

    def _relative_action_chunks(self) -> torch.Tensor:
        """(windows, horizon, Da) action chunks of this split, relative to each window's
        current joint state (observation step ``n_obs_steps - 1``)."""
        steps = self.sampler.window_steps(np.arange(len(self.sampler)))
        action = torch.from_numpy(self._low_dim["action"][steps])
        state = torch.from_numpy(self._low_dim[STATE_KEY][steps[:, self.n_obs_steps - 1]])
        return to_relative(action, state, self.relative_dims)

    def get_all_actions(self) -> torch.Tensor:
        return torch.from_numpy(self._low_dim["action"][self._training_rows()].astype(np.float32))

    # ------------------------------------------------------------------ samples
    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        sample = self.sampler.sample_sequence(idx)
        obs = {
            k: frames_to_tensor(sample[k], self.rgb_hw[k], self.rgb_dtype) for k in self.rgb_keys
        }
        for key in self.low_dim_keys:
            obs[key] = torch.from_numpy(sample[key].astype(np.float32, copy=False))
        action = torch.from_numpy(sample["action"].astype(np.float32, copy=False))
        return {"obs": obs, "action": action}

    def __repr__(self) -> str:
        return (
            f"PouringImageDataset({self.dataset_path}, samples={len(self)}, "
            f"train_episodes={int(self.train_mask.sum())}, "
            f"val_episodes={int(self.val_mask.sum())}, "
            f"rgb={self.rgb_keys}, low_dim={self.low_dim_keys})"
        )
