"""Ground truth of a simulated demonstration for the force analysis: the held mass and the
grasp step of the pouring arm.

The simulator records grain counts per step (``data/grains_source`` ...) and the fill per
episode; the mass in the source container is the source count times the grain mass.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

import numpy as np

from diffpour.force.arms import gripper_column

# Empty source container of the simulated workcell [kg] (diffpour.sim.scene.SceneConfig).
DEFAULT_CONTAINER_MASS = 0.12
# data/object_state: source position (3), quaternion (4), target position (3), quaternion (4)
SOURCE_Z = 2


def container_mass(attrs: Mapping) -> float:
    """Mass of the empty source container [kg]: the dataset's ``source_container_mass``
    attribute when recorded, else the simulated workcell's."""
    return float(attrs.get("source_container_mass", DEFAULT_CONTAINER_MASS))


def grasp_index(episode: Mapping[str, np.ndarray], arm: str = "left",
                threshold: float = 0.5) -> int:
    """First step at which the arm's gripper command closes (>= threshold); 0 if never."""
    closed = np.flatnonzero(np.asarray(episode["robot_state"])[:, gripper_column(arm)]
                            >= threshold)
    return int(closed[0]) if len(closed) else 0


def loaded_reference_index(episode: Mapping[str, np.ndarray], arm: str = "left",
                           delay_s: float = 2.0) -> int:
    """A step soon after the grasp at which the container hangs on the arm (lifted, nearly
    still), to measure the initial load: the first step of the simulator expert's APPROACH
    when the episode has phases, else ``delay_s`` after the gripper closed."""
    grasp = grasp_index(episode, arm)
    if "phase" in episode:
        from diffpour.force.segmentation import simulator_phase_names

        approach = simulator_phase_names().index("APPROACH")
        hits = np.flatnonzero(np.asarray(episode["phase"]) == approach)
        if len(hits):
            return int(hits[0])
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    later = np.flatnonzero(t >= t[grasp] + delay_s)
    return int(later[0]) if len(later) else len(t) - 1


def grain_mass(episode: Mapping[str, np.ndarray], attrs: Mapping, episode_index: int):
    """Mass of one grain [kg] of this episode, or None when it cannot be known.

    Looks for ``data/grain_mass`` (per step), then ``attrs["grain_mass"]`` / ``attrs
    ["fill_mass"]`` (one value, or one per episode; a fill mass is shared by the grains counted
    at the first step), then the fill the simulator's collection recorded per episode
    (``attrs["sim_collection"]["episode_fill"]``). An older simulated collection that records
    none is replayed: the simulator's reset with the episode's seed draws the same fill, which
    is checked against the episode's grain count.
    """
    if "grain_mass" in episode:
        return float(np.asarray(episode["grain_mass"]).reshape(-1)[0])
    n_grains = _grain_count(episode)
    for key in ("grain_mass", "fill_mass"):
        if key not in attrs:
            continue
        value = attrs[key]
        value = value[episode_index] if isinstance(value, list | tuple) else value
        if key == "grain_mass":
            return float(value)
        return float(value) / n_grains if n_grains else None
    collection = attrs.get("sim_collection") or {}
    fills = collection.get("episode_fill") or []
    if episode_index < len(fills) and fills[episode_index]["n_grains"] == n_grains:
        return float(fills[episode_index]["fill_mass"]) / n_grains
    seeds = collection.get("episode_seeds") or []
    if episode_index < len(seeds) and n_grains:
        fill, count = simulated_fill(int(seeds[episode_index]))
        if count == n_grains:
            return fill / count
    return None


def _grain_count(episode: Mapping[str, np.ndarray]) -> int:
    keys = [k for k in ("grains_source", "grains_target", "grains_spilled", "grains_flight")
            if k in episode]
    return sum(int(np.asarray(episode[k])[0]) for k in keys)


@lru_cache(maxsize=256)
def simulated_fill(seed: int) -> tuple[float, int]:
    """(fill mass [kg], grain count) the simulator draws for ``seed`` (default env config)."""
    env = _fill_probe_env()
    env.reset(seed=seed)
    info = env.info()
    return float(info["fill_mass"]), int(info["grains"]["total"])


@lru_cache(maxsize=1)
def _fill_probe_env():
    from diffpour.sim.pouring_env import PouringEnv

    return PouringEnv(cameras=(), image_size=(16, 16))


def true_held_mass(episode: Mapping[str, np.ndarray], attrs: Mapping, episode_index: int = 0,
                   arm: str = "left", lift_threshold: float = 0.005) -> np.ndarray | None:
    """Mass [kg] the pouring arm holds at each step: container + grains in it while the
    gripper is closed and (where ``data/object_state`` gives the source pose) the container is
    off the table by more than ``lift_threshold`` [m]; 0 otherwise. None without grain counts
    and grain mass."""
    if "grains_source" not in episode:
        return None
    mass = grain_mass(episode, attrs, episode_index)
    if mass is None:
        return None
    content = np.asarray(episode["grains_source"], dtype=np.float64) * mass
    held = np.asarray(episode["robot_state"])[:, gripper_column(arm)] >= 0.5
    if "object_state" in episode:
        source_z = np.asarray(episode["object_state"], dtype=np.float64)[:, SOURCE_Z]
        held &= source_z > source_z[0] + lift_threshold
    return np.where(held, container_mass(attrs) + content, 0.0)
