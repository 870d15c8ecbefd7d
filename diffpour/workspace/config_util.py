"""Config helpers of the entry points (train.py, eval.py, serving): the resolvers their
configs use, and the device choice.

The obs variant and instantiation helpers that building a policy needs are in
:mod:`diffpour.common.config`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from diffpour.common import config, distributed

# The configs of the entry points (train.py, eval.py, python -m ...), beside the package.
CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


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
    config.register_resolvers()  # ${obs_shape_meta:...}, also registered by its own import
    OmegaConf.register_new_resolver("checkpoint_run_dir", checkpoint_run_dir, replace=True)
    OmegaConf.register_new_resolver("eval_base_dir", eval_base_dir, replace=True)
    # Like Hydra's ${now:...}, but one time for all ranks of a multi-process run, so that
    # they resolve the same run directory.
    OmegaConf.register_new_resolver(
        "launch_time", lambda pattern: distributed.launch_time().strftime(pattern),
        use_cache=True, replace=True,
    )


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA when available, else CPU; anything else is passed to torch."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"training.device={name!r}, but CUDA is not available here; use 'auto'")
    return device


register_resolvers()
