"""The small dataset the torque notebook analyses, made on first use when missing.

``source="sim"`` collects demonstrations with the simulator's scripted expert (ground-truth
phases, grain counts, the estimated wrench); ``"synthetic"`` writes the simulator-free
synthetic dataset (no ground truth); ``"auto"`` tries the simulator first.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from diffpour.common.replay_buffer import ReplayBuffer

SOURCES = ("auto", "sim", "synthetic")


def _collect_with_simulator(path: Path, n_episodes: int, seed: int) -> None:
    collect = importlib.import_module("diffpour.sim.collect")
    collect.collect_demonstrations(output=str(path), n_episodes=n_episodes, seed=seed,
                                   image_size=(24, 32), n_workers=1)


def _write_synthetic(path: Path, n_episodes: int, seed: int) -> None:
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

    write_synthetic_pouring_dataset(path, n_episodes=n_episodes, episode_length=120,
                                    image_shape=(24, 32), seed=seed)


def ensure_demo_dataset(path: str | Path, n_episodes: int = 2, source: str = "auto",
                        seed: int = 0) -> tuple[Path, str]:
    """Return ``(path, how)``: the existing dataset at ``path`` ("existing"), or a new one
    made by the simulator ("sim") or the synthetic generator ("synthetic")."""
    if source not in SOURCES:
        raise ValueError(f"dataset source must be one of {SOURCES}, found {source!r}")
    path = Path(path)
    if path.exists():
        rb = ReplayBuffer.open(path, mode="r")
        if rb.n_episodes == 0:
            raise ValueError(f"dataset {path} exists but holds no episodes")
        return path, "existing"
    path.parent.mkdir(parents=True, exist_ok=True)
    if source in ("auto", "sim"):
        try:
            _collect_with_simulator(path, n_episodes, seed)
            return path, "sim"
        except (ImportError, AttributeError) as err:
            if source == "sim":
                raise RuntimeError(f"the simulator's collection is not available: {err}") from err
    _write_synthetic(path, n_episodes, seed)
    return path, "synthetic"
