"""Offline evaluation on recorded data: error of the executed action chunk per dimension.

Real demonstrations have no simulator to roll out in; what can be measured is how far the
actions a policy would execute are from the demonstrator's, on episodes it did not train on,
and whether that beats the trivial policy that holds the arms still
(:func:`executed_chunk_errors`, shared with the training workspace's validation sampling).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import torch
import tqdm
from torch.utils.data import ConcatDataset, DataLoader, Subset

from diffpour.common.pytorch_util import to_device
from diffpour.common.schema import ACTION_NAMES
from diffpour.env_runner.base_runner import BaseRunner
from diffpour.model.common.action_representation import STATE_KEY
from diffpour.policy.diffusion_unet_hybrid_image_policy import execution_slice

# Names of the action dimensions of the kuka_pouring schema (same as robot_state).
KUKA_ACTION_NAMES = list(ACTION_NAMES)
RESULT_FILE = "offline_action_error.json"


def hold_still_dims(shape_meta) -> int | None:
    """How many leading action dims are compared with holding still: the arm joints
    (``shape_meta.action.joint_dims``); None without them or without a ``robot_state``
    observation."""
    joint_dims = shape_meta["action"].get("joint_dims")
    return int(joint_dims) if joint_dims and STATE_KEY in shape_meta["obs"] else None


def executed_chunk_errors(
    executed: torch.Tensor, batch, n_obs_steps: int, n_action_steps: int,
    n_latency_steps: int, joint_dims: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean absolute joint error [rad] per window: of the executed chunk, and of holding still.

    ``executed`` (B, n_action_steps, Da) is the policy's ``action`` for the dataset windows
    ``batch`` (``action`` (B, horizon, Da), ``obs["robot_state"]`` (B, >=n_obs_steps, Ds),
    un-normalised); it is compared with the window's actions at the executed steps
    (:func:`execution_slice`). The hold-still baseline repeats the current joint position
    (``robot_state`` at observation step ``n_obs_steps - 1``) at every executed step. Only
    the first ``joint_dims`` dims count: the gripper commands (0..1, not radians) are left
    out. Returns two (B,) tensors.
    """
    target = batch["action"][:, execution_slice(n_obs_steps, n_action_steps, n_latency_steps)]
    if executed.shape != target.shape:
        raise ValueError(
            f"executed chunk of shape {tuple(executed.shape)}, but the window's executed "
            f"steps have shape {tuple(target.shape)}"
        )
    target = target[..., :joint_dims]
    current = batch["obs"][STATE_KEY][:, n_obs_steps - 1, None, :joint_dims]
    chunk = (executed[..., :joint_dims] - target).abs().mean(dim=(1, 2))
    hold_still = (current.to(target.dtype) - target).abs().mean(dim=(1, 2))
    return chunk, hold_still


def hold_still_summary(chunk: torch.Tensor, hold_still: torch.Tensor) -> dict[str, float]:
    """Means of :func:`executed_chunk_errors` over windows, and their ratio (< 1: the policy
    is closer to the demonstration than holding still; NaN when holding still is exact)."""
    chunk_error, hold_error = float(chunk.mean()), float(hold_still.mean())
    return {
        "chunk_error": chunk_error,
        "hold_still_error": hold_error,
        "chunk_error_vs_hold_still": chunk_error / hold_error if hold_error > 0 else math.nan,
    }


class OfflineActionErrorRunner(BaseRunner):
    """Mean squared error (robot units) of ``predict_action`` against the recorded actions,
    and the joints' mean absolute error [rad] against holding still
    (``offline/chunk_error``, ``offline/hold_still_error``, ``offline/chunk_error_vs_hold_still``,
    see :func:`executed_chunk_errors`).

    ``episodes="val"`` uses the dataset's validation episodes; ``"all"`` every episode
    (for a held-out recording given as the dataset). Every ``window_stride``-th window is
    evaluated, at most ``max_windows``; the compared chunk is the executed one,
    ``action[execution_slice(n_obs_steps, n_action_steps, n_latency_steps)]``.
    """

    def __init__(
        self,
        output_dir: str | os.PathLike,
        dataset,
        episodes: str = "val",
        window_stride: int = 1,
        max_windows: int | None = None,
        batch_size: int = 32,
        num_workers: int = 0,
        seed: int = 0,
        action_names: list[str] | None = None,
    ):
        super().__init__(output_dir)
        if episodes not in ("val", "all"):
            raise ValueError(f"eval_runner.episodes: expected 'val' or 'all', found {episodes!r}")
        if window_stride < 1:
            raise ValueError(f"eval_runner.window_stride: expected >= 1, found {window_stride}")
        self.dataset = dataset
        self.episodes = episodes
        self.window_stride = window_stride
        self.max_windows = max_windows
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.action_names = action_names

    def _windows(self):
        val = self.dataset.get_validation_dataset()
        if self.episodes == "val":
            if len(val) == 0:
                raise ValueError(
                    "offline evaluation on validation episodes, but the dataset has none "
                    "(task.dataset.val_ratio=0?); train with val_ratio > 0, or evaluate a "
                    "held-out recording with task.dataset_path=... task.eval_runner.episodes=all"
                )
            source = val
        else:
            source = ConcatDataset([d for d in (self.dataset, val) if len(d) > 0])
        indices = list(range(0, len(source), self.window_stride))
        if self.max_windows is not None:
            indices = indices[: self.max_windows]
        return Subset(source, indices)

    @torch.no_grad()
    def run(self, policy) -> dict[str, float]:
        windows = self._windows()
        loader = DataLoader(
            windows, batch_size=self.batch_size, shuffle=False, num_workers=self.num_workers
        )
        steps = execution_slice(policy.n_obs_steps, policy.n_action_steps, policy.n_latency_steps)
        joint_dims = hold_still_dims(self.dataset.shape_meta)
        chunk_errors, hold_still_errors = [], []
        generator = torch.Generator(device=policy.device).manual_seed(self.seed)
        sq_sum = None
        count = 0
        for batch in tqdm.tqdm(loader, desc="Offline evaluation", leave=False):
            batch = to_device(batch, policy.device)
            executed = policy.predict_action(batch["obs"], generator=generator)["action"]
            target = batch["action"][:, steps]
            err = ((executed - target) ** 2).sum(dim=(0, 1)).double().cpu()
            sq_sum = err if sq_sum is None else sq_sum + err
            count += target.shape[0] * target.shape[1]
            if joint_dims is not None:
                chunk, hold_still = executed_chunk_errors(
                    executed, batch, policy.n_obs_steps, policy.n_action_steps,
                    policy.n_latency_steps, joint_dims,
                )
                chunk_errors.append(chunk.double().cpu())
                hold_still_errors.append(hold_still.double().cpu())
        per_dim = (sq_sum / count).numpy()
        names = self.action_names or (
            KUKA_ACTION_NAMES if len(per_dim) == len(KUKA_ACTION_NAMES)
            else [f"dim_{i}" for i in range(len(per_dim))]
        )
        if len(names) != len(per_dim):
            raise ValueError(
                f"eval_runner.action_names: {len(names)} names for {len(per_dim)} action dims"
            )
        metrics = {"offline/action_mse": float(per_dim.mean())}
        for name, value in zip(names, per_dim, strict=True):
            metrics[f"offline/action_mse/{name}"] = float(value)
        metrics["offline/n_windows"] = float(len(windows))
        vs_hold_still = (
            hold_still_summary(torch.cat(chunk_errors), torch.cat(hold_still_errors))
            if chunk_errors else {}
        )
        metrics.update({f"offline/{key}": value for key, value in vs_hold_still.items()})
        self.output_dir.mkdir(parents=True, exist_ok=True)
        with open(self.output_dir / RESULT_FILE, "w", encoding="utf-8") as f:
            json.dump(
                {
                    "episodes": self.episodes,
                    "n_windows": len(windows),
                    "action_mse": float(per_dim.mean()),
                    "action_rmse_per_dim": dict(zip(names, np.sqrt(per_dim).tolist(), strict=True)),
                    "action_mse_per_dim": dict(zip(names, per_dim.tolist(), strict=True)),
                    "joint_abs_error_vs_hold_still": vs_hold_still,
                },
                f,
                indent=2,
            )
        return metrics
