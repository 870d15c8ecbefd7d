"""Training windows from a ``kuka_pouring`` replay buffer (real or simulated demos)."""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.sampler import SequenceSampler, downsample_mask, get_val_mask
from diffpour.common.schema import COMMAND_OFFSET
from diffpour.dataset.base_dataset import BaseImageDataset
from diffpour.dataset.obs_adapter import RGB_DTYPES, ObservationAdapter
from diffpour.dataset.progress_cache import store_progress
from diffpour.dataset.progress_obs import PROGRESS_KEY, progress_settings, recorded_settings
from diffpour.dataset.shape_meta import check_finite, validate_against_shape_meta
from diffpour.model.common.action_representation import STATE_KEY, to_relative
from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer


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

    ``progress``: settings of ``pour_progress`` (:class:`~diffpour.force.progress.
    ProgressConfig` fields), when the observations include it; what the store records (a
    simulated store's ``torque_recording``, the containers' masses) stands in for the
    defaults, and a setting that contradicts it is refused. It is computed episode by
    episode; ``progress_cache_dir`` keeps each episode's values there, so that loading the
    store again does not compute them again (:mod:`diffpour.dataset.progress_cache`), and
    ``progress_workers`` processes compute the episodes not kept yet.

    ``obs_adapter`` (:class:`~diffpour.dataset.obs_adapter.ObservationAdapter`) turns the
    stored steps into the policy's observations; the rollouts and the policy server use the
    same one, and the workspace saves it with the policy.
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
        progress: Mapping[str, Any] | None = None,
        progress_cache_dir: str | os.PathLike | None = None,
        progress_workers: int = 1,
    ):
        super().__init__()
        if rgb_dtype not in RGB_DTYPES:
            raise ValueError(f"rgb_dtype must be one of {RGB_DTYPES}, found {rgb_dtype!r}")
        if n_obs_steps < 1 or n_obs_steps > horizon:
            raise ValueError(f"n_obs_steps must be in [1, horizon={horizon}], found {n_obs_steps}")
        try:
            # The policy's observation, built the same way at run time (rollouts, server).
            adapter = ObservationAdapter(shape_meta, n_obs_steps, torque_representation, tool,
                                         action_representation, progress)
        except ValueError as err:
            raise ValueError(f"dataset {dataset_path}: {err}") from None
        on_disk = ReplayBuffer.open(dataset_path, mode="r")
        if adapter.observes_progress:  # with the settings the store was recorded with
            settings = progress_settings(progress, recorded_settings(on_disk.attrs),
                                         f"dataset {dataset_path}")
            adapter = dataclasses.replace(adapter, progress=settings)
        self.obs_adapter = adapter
        self.relative_dims = adapter.relative_dims
        self.dataset_path = str(dataset_path)
        self.shape_meta = adapter.shape_meta
        self.horizon = int(horizon)
        self.n_obs_steps = int(n_obs_steps)
        self.n_action_steps = int(n_action_steps)
        self.n_latency_steps = int(n_latency_steps)
        self.torque_representation = torque_representation
        self.action_representation = action_representation
        self.rgb_dtype = rgb_dtype
        self.seed = seed

        specs = adapter.specs
        self.action_shape = tuple(adapter.shape_meta["action"]["shape"])
        self.rgb_keys = [s.key for s in specs if s.type == "rgb"]
        self.low_dim_keys = [s.key for s in specs if s.type == "low_dim"]

        validate_against_shape_meta(on_disk, specs, self.action_shape, self.dataset_path)
        # A derived key the store holds is read as stored; the adapter computes the others.
        stored = [k for k in self.low_dim_keys if k in on_disk and k != PROGRESS_KEY]
        inputs = adapter.conversion_inputs(stored)
        keys = self.rgb_keys + stored + ["action"]
        extra = [k for k in inputs if k not in keys]
        if adapter.observes_progress and COMMAND_OFFSET in on_disk:
            # The servo replay's targets in perturbed demonstrations (diffpour.sim.perturbation).
            extra.append(COMMAND_OFFSET)
        for key in extra:
            if key not in on_disk:
                raise ValueError(
                    f"dataset {self.dataset_path}: the observation is computed from "
                    f"'data/{key}' (derived keys {adapter.derived_keys}, torque_representation="
                    f"{adapter.torque_representation!r}), which the store lacks"
                )
        keys += extra
        if in_memory:
            self.replay_buffer = ReplayBuffer.copy_from_path(self.dataset_path, keys=keys)
        else:
            self.replay_buffer = on_disk
        self._low_dim = {k: np.asarray(self.replay_buffer[k][:]) for k in stored}
        self._low_dim["action"] = np.asarray(self.replay_buffer["action"][:])
        check_finite(self.replay_buffer, list(self._low_dim), self.dataset_path, self._low_dim)
        if inputs:
            raw = {k: self._low_dim[k] for k in stored}
            raw.update({k: np.asarray(self.replay_buffer[k][:]) for k in extra})
            if adapter.observes_progress:
                # Episode by episode: the tracker never runs across two.
                raw[PROGRESS_KEY] = store_progress(
                    {**raw, "action": self._low_dim["action"]}, self.replay_buffer.episode_ends,
                    adapter.progress_config, adapter.progress_model,
                    model_settings=adapter.tool, cache_dir=progress_cache_dir,
                    n_workers=progress_workers)
            # Every step at once: the derived keys and the torque the policy observes.
            observed = self.obs_adapter.observe(raw)
            self._low_dim.update({k: observed[k] for k in self.low_dim_keys})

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
        obs = self.obs_adapter.window_tensors(sample, self.rgb_dtype)
        action = torch.from_numpy(sample["action"].astype(np.float32, copy=False))
        return {"obs": obs, "action": action}

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        """A batch's samples, as ``[self[i] for i in indices]`` (the DataLoader calls this
        with a batch's indices). Without cameras they are gathered in one index per key."""
        if self.rgb_keys:  # frames are decoded and resized one window at a time
            return [self[i] for i in indices]
        windows = self.sampler.sample_sequences(indices)
        obs = self.obs_adapter.window_tensors(windows, self.rgb_dtype)
        action = torch.from_numpy(windows["action"].astype(np.float32, copy=False))
        return [
            {"obs": {key: value[i] for key, value in obs.items()}, "action": action[i]}
            for i in range(len(action))
        ]

    def __repr__(self) -> str:
        return (
            f"PouringImageDataset({self.dataset_path}, samples={len(self)}, "
            f"train_episodes={int(self.train_mask.sum())}, "
            f"val_episodes={int(self.val_mask.sum())}, "
            f"rgb={self.rgb_keys}, low_dim={self.low_dim_keys})"
        )
