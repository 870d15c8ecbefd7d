"""Checkpoint files: plain tensors and containers plus the resolved config, written atomically.

A checkpoint is one ``torch.save`` file whose content ``torch.load(weights_only=True)`` reads:
tensors, numbers, strings, lists, tuples and dicts only (no pickled classes or code), so
loading a checkpoint never runs code from it. The run config travels inside as YAML twice:
resolved (the record of what ran) and as composed, with its interpolations (to rebuild the
run with overrides, e.g. another dataset path at evaluation).

Writes go to a temporary file in the same directory, are flushed and fsync'ed, and then
replace the target with ``os.replace`` (:mod:`diffpour.common.atomic_write`): a process
killed at any moment leaves either the old or the new checkpoint, never a truncated one.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from diffpour.common.atomic_write import TMP_SUFFIX, atomic_open, fsync_dir, tmp_path_for

FORMAT_NAME = "diffpour-checkpoint"
FORMAT_VERSION = 1

_PLAIN_SCALARS = (bool, int, float, str, bytes, type(None))


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable or not a diffpour checkpoint."""


@dataclass
class Checkpoint:
    """What a checkpoint file holds: the config (YAML text) and the state tree."""

    config_yaml: str
    state: dict[str, Any] = field(default_factory=dict)
    config_source_yaml: str | None = None


def check_plain(obj: Any, where: str = "state") -> None:
    """Raise TypeError naming the first value that ``weights_only`` loading would refuse."""
    if isinstance(obj, torch.Tensor) or isinstance(obj, _PLAIN_SCALARS):
        return
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            if not isinstance(key, (str, int)):
                raise TypeError(f"{where}: key {key!r} is {type(key).__name__}, not str/int")
            check_plain(value, f"{where}[{key!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            check_plain(value, f"{where}[{i}]")
        return
    raise TypeError(
        f"{where} is a {type(obj).__module__}.{type(obj).__name__}; a checkpoint holds only "
        "tensors, numbers, strings, lists, tuples and dicts"
    )


def save_checkpoint(
    path: str | os.PathLike,
    config_yaml: str,
    state: dict[str, Any],
    config_source_yaml: str | None = None,
) -> Path:
    """Write ``state`` and the config texts to ``path`` atomically; return the path."""
    path = Path(path)
    check_plain(state)
    payload = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "config_yaml": config_yaml,
        "config_source_yaml": config_source_yaml,
        "state": state,
    }
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def _format_of(payload: Any) -> str:
    return payload.get("format") if isinstance(payload, dict) else type(payload).__name__


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only`` loading)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for damaged or foreign files
        raise CheckpointError(f"checkpoint {path}: cannot be read ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise CheckpointError(
            f"checkpoint {path}: not a diffpour checkpoint (expected format {FORMAT_NAME!r}, "
            f"found {_format_of(payload)!r})"
        )
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {payload.get('version')}, "
            f"this diffpour reads version {FORMAT_VERSION}"
        )
    return Checkpoint(
        config_yaml=payload["config_yaml"],
        state=payload["state"],
        config_source_yaml=payload.get("config_source_yaml"),
    )


def link_or_copy(src: Path, dst: Path) -> None:
    """Make ``dst`` an atomic hard link to ``src`` (copy where links are not supported)."""
    tmp = tmp_path_for(dst)
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    fsync_dir(dst.parent)


def remove_stale_tmp_files(directory: Path, max_age_s: float = 0.0) -> list[Path]:
    """Delete temporary files left by killed writers in ``directory``; return them."""
    removed = []
    if not directory.is_dir():
        return removed
    now = time.time()
    for tmp in directory.glob(f".*{TMP_SUFFIX}"):
        if now - tmp.stat().st_mtime >= max_age_s:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


class TopKCheckpointManager:
    """Keeps the ``k`` best checkpoints by a monitored metric.

    Its state (file name → metric value) is saved inside every checkpoint, so a resumed run
    keeps the same ranking. Files are hard links of ``latest`` where the file system allows.
    """

    def __init__(
        self, save_dir: str | os.PathLike | None, monitor_key: str, mode: str = "min", k: int = 1
    ):
        if mode not in ("min", "max"):
            raise ValueError(f"checkpoint.topk.mode: expected 'min' or 'max', found {mode!r}")
        if k < 0:
            raise ValueError(f"checkpoint.topk.k: expected >= 0, found {k}")
        self.save_dir = Path(save_dir) if save_dir is not None else None
        self.monitor_key = monitor_key
        self.mode = mode
        self.k = k
        self.entries: dict[str, float] = {}

    def filename(self, epoch: int, value: float) -> str:
        key = self.monitor_key.replace("/", "_")
        return f"epoch={epoch:04d}-{key}={value:.4f}.ckpt"

    def _rank(self, value: float) -> float:
        return value if self.mode == "min" else -value

    def propose(self, epoch: int, metrics: Mapping[str, float]) -> tuple[str | None, list[str]]:
        """Decide for this epoch; return (new file name or None, file names to delete).

        The entries are updated at once so that the checkpoint written next carries them.
        """
        if self.k == 0 or self.monitor_key not in metrics:
            return None, []
        value = float(metrics[self.monitor_key])
        if not math.isfinite(value):
            return None, []
        name = self.filename(epoch, value)
        candidates = dict(self.entries)
        candidates[name] = value
        ranked = sorted(candidates, key=lambda n: self._rank(candidates[n]))
        keep = ranked[: self.k]
        if name not in keep:
            return None, []
        evicted = [n for n in ranked[self.k :]]
        self.entries = {n: candidates[n] for n in keep}
        return name, evicted

    def commit(self, latest: Path, new_name: str | None, evicted: list[str]) -> None:
        """Materialise the decision of :meth:`propose` once ``latest`` has been written."""
        if new_name is not None:
            link_or_copy(latest, self.save_dir / new_name)
        for name in evicted:
            (self.save_dir / name).unlink(missing_ok=True)

    def state_dict(self) -> dict[str, Any]:
        return {
            "monitor_key": self.monitor_key,
            "mode": self.mode,
            "k": self.k,
            "entries": dict(self.entries),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        # Entries whose file did not get written (killed between latest and the link) drop out;
        # a ranking by another metric than the configured one is started afresh.
        if state.get("monitor_key") != self.monitor_key or state.get("mode") != self.mode:
            self.entries = {}
            return
        self.entries = {
            name: float(value)
            for name, value in state.get("entries", {}).items()
            if self.save_dir is None or (self.save_dir / name).is_file()
        }
