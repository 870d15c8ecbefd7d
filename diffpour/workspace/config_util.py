"""Config helpers shared by train.py, eval.py and the workspaces."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.errors import InstantiationException
from omegaconf import DictConfig, OmegaConf, open_dict

from diffpour.common import distributed
from diffpour.common.config import to_plain


def select_shape_meta(task_shape_meta: Mapping, obs_keys: Sequence[str]) -> dict:
    """The task's shape_meta restricted to the observation keys of an obs variant.

    This is the only place where a variant meets a task: :func:`apply_obs_variant` stores
    the result as the config's top-level ``shape_meta``, which the dataset, the policy and
    the env runner receive (``${shape_meta}`` in the configs).
    """
    task_shape_meta = to_plain(task_shape_meta)
    obs_keys = list(to_plain(obs_keys))
    available = list(task_shape_meta.get("obs", {}))
    unknown = [key for key in obs_keys if key not in available]
    if unknown:
        raise ValueError(
            f"obs.keys asks for {unknown}, which the task's shape_meta does not provide; "
            f"available observation keys: {available}"
        )
    if len(set(obs_keys)) != len(obs_keys):
        raise ValueError(f"obs.keys lists a key twice: {obs_keys}")
    if not obs_keys:
        raise ValueError("obs.keys is empty; pick at least one of: " + ", ".join(available))
    if "action" not in task_shape_meta:
        raise ValueError("the task's shape_meta has no 'action' entry")
    return {
        "obs": {key: task_shape_meta["obs"][key] for key in available if key in obs_keys},
        "action": task_shape_meta["action"],
    }


def checkpoint_run_dir(checkpoint: Any) -> str:
    """The run directory of ``<run>/checkpoints/<name>.ckpt`` (else the file's folder).

    Without an existing checkpoint file it answers ``outputs``: eval.py then stops with a
    clear message, which Hydra cannot give while it still sets up its run directory.
    """
    if not isinstance(checkpoint, str) or not Path(checkpoint).is_file():
        return "outputs"
    parent = Path(checkpoint).parent
    return str(parent.parent if parent.name == "checkpoints" else parent)


def eval_base_dir(checkpoint: Any, sweep_dir: Any) -> str:
    """Where eval.py writes: the sweep directory when one is given, else the checkpoint's run."""
    if isinstance(sweep_dir, str) and Path(sweep_dir).is_dir():
        return sweep_dir
    return checkpoint_run_dir(checkpoint)


def register_resolvers() -> None:
    """Make the resolvers of the configs available to OmegaConf (idempotent)."""
    OmegaConf.register_new_resolver("checkpoint_run_dir", checkpoint_run_dir, replace=True)
    OmegaConf.register_new_resolver("eval_base_dir", eval_base_dir, replace=True)
    # Like Hydra's ${now:...}, but one time for all ranks of a multi-process run, so that
    # they resolve the same run directory.
    OmegaConf.register_new_resolver(
        "launch_time", lambda pattern: distributed.launch_time().strftime(pattern),
        use_cache=True, replace=True,
    )


def apply_obs_variant(cfg: DictConfig) -> DictConfig:
    """Set ``cfg.shape_meta`` to the task's shape_meta restricted to ``cfg.obs.keys``.

    Fails, naming task and variant, when the variant asks for a key the task lacks.
    Idempotent; call it again after changing ``task`` or ``obs``.
    """
    try:
        shape_meta = select_shape_meta(cfg.task.shape_meta, cfg.obs["keys"])
    except ValueError as exc:
        raise ValueError(
            f"obs variant '{cfg.obs.get('name', '?')}' does not fit task "
            f"'{cfg.task.get('name', '?')}': {exc}"
        ) from None
    with open_dict(cfg):
        cfg.shape_meta = shape_meta
    return cfg


def instantiate(node: DictConfig, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate`` that raises the component's own error (e.g. the dataset's
    message about a store that does not fit shape_meta) instead of Hydra's wrapper."""
    try:
        return hydra.utils.instantiate(node, **kwargs)
    except InstantiationException as exc:
        if exc.__cause__ is None:
            raise
        raise exc.__cause__ from None


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA when available, else CPU; anything else is passed to torch."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"training.device={name!r}, but CUDA is not available here; use 'auto'")
    return device


register_resolvers()
