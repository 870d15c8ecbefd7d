"""The small dataset the torque notebook analyses, made on first use when missing.

``source="sim"`` collects demonstrations with the simulator's scripted expert (ground-truth
phases, grain counts, the estimated wrench); ``"synthetic"`` writes the simulator-free
synthetic dataset (no ground truth); ``"auto"`` tries the simulator first.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path

from diffpour.common.replay_buffer import ReplayBuffer

SOURCES = ("auto", "sim", "synthetic")


def collect_with_simulator(path: Path, n_episodes: int, seed: int = 0, n_workers: int = 1,
                           cameras: bool = True, env_kwargs: Mapping | None = None) -> dict:
    """Scripted demonstrations at ``path`` (tops up an interrupted or smaller collection).
    Images are rendered tiny (24 x 32), or not at all with ``cameras=False``: the force
    analysis does not need them. ``env_kwargs``: other PouringEnvConfig fields (e.g.
    ``interpolate_targets``)."""
    collect = importlib.import_module("diffpour.sim.collect")
    env_kwargs = {**(env_kwargs or {}), **({} if cameras else {"cameras": ()})}
    return collect.collect_demonstrations(output=str(path), n_episodes=n_episodes,
                                          seed_offset=seed, n_workers=n_workers,
                                          render_size=(24, 32), env_kwargs=env_kwargs)


def _write_synthetic(path: Path, n_episodes: int, seed: int) -> None:
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

    write_synthetic_pouring_dataset(path, n_episodes=n_episodes, episode_length=120,
                                    image_shape=(24, 32), seed=seed)


def ensure_demo_dataset(path: str | Path, n_episodes: int = 2, source: str = "auto",
                        seed: int = 0, n_workers: int = 1, cameras: bool = True,
                        top_up: bool = False,
                        env_kwargs: Mapping | None = None) -> tuple[Path, str]:
    """Return ``(path, how)``: the existing dataset at ``path`` ("existing"), or one made by
    the simulator ("sim", with ``env_kwargs`` for its PouringEnvConfig) or the synthetic
    generator ("synthetic"). With ``top_up`` a simulated collection with fewer than
    ``n_episodes`` episodes is completed."""
    if source not in SOURCES:
        raise ValueError(f"dataset source must be one of {SOURCES}, found {source!r}")
    path = Path(path)
    if path.exists():
        rb = ReplayBuffer.open(path, mode="r")
        simulated = "phase" in rb
        if top_up and simulated and rb.n_episodes < n_episodes and source != "synthetic":
            collect_with_simulator(path, n_episodes, seed, n_workers, cameras, env_kwargs)
            return path, "sim"
        if rb.n_episodes == 0:
            raise ValueError(f"dataset {path} exists but holds no episodes")
        return path, "existing"
    path.parent.mkdir(parents=True, exist_ok=True)
    if source in ("auto", "sim"):
        try:
            collect = importlib.import_module("diffpour.sim.collect")
        except ImportError as err:
            if source == "sim":
                raise RuntimeError(f"the simulator's collection is not available: {err}") from err
        else:
            del collect
            collect_with_simulator(path, n_episodes, seed, n_workers, cameras, env_kwargs)
            return path, "sim"
    _write_synthetic(path, n_episodes, seed)
    return path, "synthetic"
