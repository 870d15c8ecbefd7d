"""Ground truth of a simulated demonstration for the force analysis: the held mass and the
grasp step of the pouring arm.

The simulator records grain counts per step (``data/grains_source`` ...) and the fill per
episode; the mass in the source container is the source count times the grain mass.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from diffpour.force.arms import gripper_column

# Empty source container of the simulated workcell [kg] (diffpour.sim.scene.SceneConfig).
DEFAULT_CONTAINER_MASS = 0.12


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


def grain_mass(episode: Mapping[str, np.ndarray], attrs: Mapping, episode_index: int):
    """Mass of one grain [kg] of this episode, or None when the dataset does not say.

    Looks for ``data/grain_mass`` (per step), then ``attrs["grain_mass"]`` / ``attrs
    ["fill_mass"]`` (one value, or one per episode); a fill mass is shared by all grains
    counted at the first step.
    """
    if "grain_mass" in episode:
        return float(np.asarray(episode["grain_mass"]).reshape(-1)[0])
    for key in ("grain_mass", "fill_mass"):
        if key not in attrs:
            continue
        value = attrs[key]
        value = value[episode_index] if isinstance(value, list | tuple) else value
        if key == "grain_mass":
            return float(value)
        counts = [k for k in ("grains_source", "grains_target", "grains_spilled")
                  if k in episode]
        n_grains = sum(int(np.asarray(episode[k])[0]) for k in counts)
        return float(value) / n_grains if n_grains else None
    return None


def true_held_mass(episode: Mapping[str, np.ndarray], attrs: Mapping, episode_index: int = 0,
                   arm: str = "left") -> np.ndarray | None:
    """Mass [kg] the pouring arm holds at each step: container + grains in it while the
    gripper is closed, 0 otherwise; None without grain counts and grain mass."""
    if "grains_source" not in episode:
        return None
    mass = grain_mass(episode, attrs, episode_index)
    if mass is None:
        return None
    content = np.asarray(episode["grains_source"], dtype=np.float64) * mass
    closed = np.asarray(episode["robot_state"])[:, gripper_column(arm)] >= 0.5
    return np.where(closed, container_mass(attrs) + content, 0.0)
