"""A checkpoint's policy, loaded for serving: the weights (EMA by default) on the device with
the observation adapter it was trained with (``policy.obs_adapter``: shape_meta, torque
representation...), and the task's control rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass
class LoadedPolicy:
    """A checkpoint's policy with what serving it needs from the run's config."""

    policy: torch.nn.Module
    shape_meta: dict
    control_hz: float | None
    source: str


def load_policy_from_checkpoint(
    checkpoint_path: str | Path, use_ema: bool = True, device: str = "auto"
) -> LoadedPolicy:
    """The checkpoint's policy (EMA weights by default) on ``device``, as it was trained.

    ``control_hz`` is the task's ``control_hz`` (or its env runner's) when the run config
    names one, else None.
    """
    from omegaconf import OmegaConf

    from diffpour.common.checkpoint import load_checkpoint
    from diffpour.policy.loading import config_from_checkpoint, load_policy
    from diffpour.workspace.config_util import resolve_device

    source = f"checkpoint {checkpoint_path}"
    checkpoint = load_checkpoint(checkpoint_path)
    cfg = config_from_checkpoint(checkpoint)
    policy = load_policy(checkpoint, cfg, use_ema=use_ema, source=source)
    resolved = config_from_checkpoint(checkpoint, resolved=True)
    control_hz = None
    for key in ("task.control_hz", "task.env_runner.control_hz"):
        value = OmegaConf.select(resolved, key, default=None)
        if value is not None:
            control_hz = float(value)
            break
    target = resolve_device(device)
    if next(iter(policy.parameters())).device != target:
        policy = policy.to(target)
    return LoadedPolicy(
        policy=policy,
        shape_meta=policy.obs_adapter.shape_meta,
        control_hz=control_hz,
        source=source,
    )
