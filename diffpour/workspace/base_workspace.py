"""A workspace owns one run directory: its config, checkpoints and logs."""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from diffpour.common.atomic_write import atomic_write_text
from diffpour.common.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from diffpour.policy.loading import config_from_checkpoint
from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.ckpt"


def capture_rng_state() -> dict[str, Any]:
    """RNG states of python, numpy and torch (CPU and every CUDA device) as plain values."""
    np_state = np.random.get_state(legacy=False)
    state = {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": np_state["bit_generator"],
            "state": {"key": np_state["key"].numpy().astype(np.uint32), "pos": np_state["pos"]},
            "has_gauss": np_state["has_gauss"],
            "gauss": np_state["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if "torch_cuda" in state and torch.cuda.is_available():
        cuda_states = state["torch_cuda"]
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class BaseWorkspace:
    """Run directory, resolved config and checkpoint I/O; subclasses implement ``run``.

    Subclasses describe what a checkpoint holds with ``state_dict`` / ``load_state_dict``
    (plain tensors and containers only, see :mod:`diffpour.common.checkpoint`).
    """

    def __init__(self, cfg: DictConfig, output_dir: str | os.PathLike | None = None):
        self.cfg = cfg
        self._output_dir = Path(output_dir) if output_dir is not None else None

    @property
    def output_dir(self) -> Path:
        if self._output_dir is None:
            try:
                from hydra.core.hydra_config import HydraConfig

                self._output_dir = Path(HydraConfig.get().runtime.output_dir)
            except ValueError:
                raise RuntimeError(
                    "the workspace has no output directory: pass output_dir= or run it "
                    "under Hydra (train.py)"
                ) from None
        return self._output_dir

    @property
    def checkpoint_dir(self) -> Path:
        return self.output_dir / CHECKPOINT_DIR

    @property
    def latest_checkpoint_path(self) -> Path:
        return self.checkpoint_dir / LATEST

    def config_yaml(self) -> str:
        return OmegaConf.to_yaml(self.cfg, resolve=True)

    def write_config(self) -> Path:
        """The resolved config of the run, beside its checkpoints."""
        return atomic_write_text(self.output_dir / CONFIG_FILE, self.config_yaml())

    def run(self) -> Any:
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path:
        path = Path(path) if path is not None else self.latest_checkpoint_path
        return save_checkpoint(
            path,
            self.config_yaml(),
            self.state_dict(),
            config_source_yaml=OmegaConf.to_yaml(self.cfg, resolve=False),
        )

    def load_checkpoint(self, path: str | os.PathLike | None = None) -> Checkpoint:
        path = Path(path) if path is not None else self.latest_checkpoint_path
        checkpoint = load_checkpoint(path)
        self.load_state_dict(checkpoint.state)
        return checkpoint

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, output_dir: str | os.PathLike | None = None
    ) -> BaseWorkspace:
        """Rebuild the workspace class named in the checkpoint's config, with its state."""
        checkpoint = load_checkpoint(path)
        cfg = config_from_checkpoint(checkpoint)
        workspace_cls = hydra.utils.get_class(cfg._target_)
        workspace = workspace_cls(cfg, output_dir=output_dir)
        workspace.load_state_dict(checkpoint.state)
        return workspace
