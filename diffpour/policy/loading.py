"""A policy from its config or from a checkpoint, for training, evaluation and serving alike.

Evaluating or serving a checkpoint imports this module, not the training workspace: the
policy is rebuilt from the run config stored in the checkpoint and given its weights and the
observation adapter it was trained with (``policy.obs_adapter``).
"""

from __future__ import annotations

import re

import torch
from omegaconf import DictConfig, OmegaConf

from diffpour.common.checkpoint import Checkpoint, CheckpointError
from diffpour.common.config import apply_obs_variant, instantiate
from diffpour.dataset.obs_adapter import OBS_ADAPTER_KEY, ObservationAdapter

# Components that moved to another module: the configs of checkpoints written before still
# name the old path.
MOVED_TARGETS = {
    "diffpour.sim.dataset.make_sim_pouring_dataset":
        "diffpour.dataset.sim_pouring_dataset.make_sim_pouring_dataset",
}


def follow_moved_targets(config_yaml: str) -> str:
    """``config_yaml`` with every ``_target_`` in :data:`MOVED_TARGETS` at its new path."""
    for old, new in MOVED_TARGETS.items():
        config_yaml = re.sub(rf"(\b_target_:\s*['\"]?){re.escape(old)}(?![\w.])",
                             rf"\g<1>{new}", config_yaml)
    return config_yaml


def config_from_checkpoint(checkpoint: Checkpoint, resolved: bool = False) -> DictConfig:
    """The run config stored in a checkpoint, with its interpolations unless ``resolved``."""
    if resolved:
        return OmegaConf.create(follow_moved_targets(checkpoint.config_yaml))
    source = checkpoint.config_source_yaml or checkpoint.config_yaml
    cfg = OmegaConf.create(follow_moved_targets(source))
    # Checkpoints saved before shape_meta was an interpolation hold its value: derive it
    # again (the same value), so that it follows an eval override of task or obs.
    if "shape_meta" in cfg and not OmegaConf.is_interpolation(cfg, "shape_meta"):
        apply_obs_variant(cfg)
    return cfg


def obs_adapter_from_checkpoint(
    checkpoint: Checkpoint, source: str = "checkpoint"
) -> ObservationAdapter:
    """The observation adapter a checkpoint's policy was trained with: saved beside its
    weights, or (checkpoints written before it was) rebuilt from the stored run config."""
    try:
        settings = checkpoint.state.get(OBS_ADAPTER_KEY)
        if settings is not None:
            return ObservationAdapter.from_dict(settings)
        return ObservationAdapter.from_config(config_from_checkpoint(checkpoint, resolved=True))
    except ValueError as err:
        raise CheckpointError(f"{source}: its observation adapter: {err}") from None


def build_policy(cfg: DictConfig) -> torch.nn.Module:
    """The untrained policy ``cfg.policy`` describes, for the obs variant ``cfg.obs``."""
    return instantiate(cfg.policy)


def load_policy(
    checkpoint: Checkpoint, cfg: DictConfig, use_ema: bool = True, source: str = "checkpoint"
) -> torch.nn.Module:
    """The policy that ``cfg`` describes, with a checkpoint's EMA (or raw) weights and its
    observation adapter (:func:`obs_adapter_from_checkpoint`) as ``policy.obs_adapter``.

    ``cfg`` must build the network the checkpoint was trained with, or the error names the
    parameters that do not fit.
    """
    key = "ema_model" if use_ema else "model"
    if key not in checkpoint.state:
        raise CheckpointError(
            f"{source}: no {key!r} weights (trained with training.use_ema=false?); "
            "evaluate with use_ema=false"
        )
    policy = build_policy(cfg)
    problems = state_dict_mismatch(policy.state_dict(), checkpoint.state[key])
    if problems:
        raise CheckpointError(f"{source} does not fit the requested config: {problems}")
    policy.load_state_dict(checkpoint.state[key])
    policy.obs_adapter = obs_adapter_from_checkpoint(checkpoint, source)
    policy.eval()
    return policy


def state_dict_mismatch(expected: dict, found: dict, show: int = 3) -> str:
    """A short account of how ``found`` differs from ``expected`` ('' when it fits)."""
    missing = [k for k in expected if k not in found]
    # A fresh policy's normalizer has no fields yet; loading creates them.
    unexpected = [k for k in found if k not in expected and not k.startswith("normalizer.")]
    resized = [
        f"{k} (checkpoint {list(found[k].shape)}, config {list(expected[k].shape)})"
        for k in expected
        if k in found and tuple(found[k].shape) != tuple(expected[k].shape)
    ]
    parts = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("resized", resized)):
        if items:
            more = f" and {len(items) - show} more" if len(items) > show else ""
            parts.append(f"{len(items)} {label}: " + ", ".join(items[:show]) + more)
    return "; ".join(parts)
