"""Ground truth of a simulated demonstration for the force analysis: the key events from the
phase labels, the held mass and the grasp step of the pouring arm.

The simulator records its expert's phase per step (``data/phase``, named by
``attrs["phase_names"]``), grain counts per step (``data/grains_source`` ...) and the fill
per episode; the mass in the source container is the source count times the grain mass.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import lru_cache

import numpy as np

from diffpour.common.schema import CONTAINERS, GRAIN_KEYS, POSE_DIM, gripper_column
from diffpour.force.segmentation import EVENT_NAMES, KeyEvents

# Empty source container of the simulated workcell [kg] (diffpour.sim.scene.SceneConfig).
DEFAULT_CONTAINER_MASS = 0.12


def container_mass(attrs: Mapping, container: str = "source") -> float:
    """Mass of an empty container [kg] ("source" or "target"): the dataset's
    ``<container>_container_mass`` attribute when recorded, else the simulated workcell's."""
    if container not in CONTAINERS:
        raise ValueError(f"container must be one of {CONTAINERS}, found {container!r}")
    return float(attrs.get(f"{container}_container_mass", DEFAULT_CONTAINER_MASS))


def held_container(arm: str) -> str:
    """The container the arm grasps in the simulated task (left: source, right: target)."""
    from diffpour.sim.pouring_env import GRASPED

    return dict(GRASPED)[arm]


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
    keys = [k for k in GRAIN_KEYS if k in episode]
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
    """Mass [kg] the arm holds at each step: its container (the left arm the source, the
    right arm the target) and the grains in it while the gripper is closed and (where
    ``data/object_state`` gives the container's pose) the container is off the table by more
    than ``lift_threshold`` [m]; 0 otherwise. None without grain counts and grain mass."""
    container = held_container(arm)
    key = f"grains_{container}"
    if key not in episode:
        return None
    mass = grain_mass(episode, attrs, episode_index)
    if mass is None:
        return None
    content = np.asarray(episode[key], dtype=np.float64) * mass
    held = np.asarray(episode["robot_state"])[:, gripper_column(arm)] >= 0.5
    if "object_state" in episode:
        z = CONTAINERS.index(container) * POSE_DIM + 2
        height = np.asarray(episode["object_state"], dtype=np.float64)[:, z]
        held &= height > height[0] + lift_threshold
    return np.where(held, container_mass(attrs, container) + content, 0.0)


def true_poured_fraction(episode: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Share of the grains that have left the source at each step (0 .. 1); None without
    grain counts."""
    if "grains_source" not in episode:
        return None
    source = np.asarray(episode["grains_source"], dtype=np.float64)
    return 1.0 - source / source[0] if source[0] > 0 else np.zeros_like(source)


def ground_truth_events(
    phase: np.ndarray, timestamps: np.ndarray | None, idle_phases: Sequence[int],
    pour_phases: Sequence[int], default_dt: float = 0.1,
) -> KeyEvents:
    """The three key events from per-step phase labels (e.g. the simulator's ``data/phase``).

    motion onset: first step whose phase is not in ``idle_phases``; pour start: first step in
    ``pour_phases``; pour end: first step after that which has left ``pour_phases``.
    """
    phase = np.asarray(phase).reshape(-1)
    t = (np.arange(len(phase)) * default_dt if timestamps is None
         else np.asarray(timestamps, dtype=np.float64))
    indices = np.full(3, -1, dtype=np.int64)
    moving = np.flatnonzero(~np.isin(phase, list(idle_phases)))
    pouring = np.isin(phase, list(pour_phases))
    if len(moving):
        indices[0] = moving[0]
    pour_steps = np.flatnonzero(pouring)
    if len(pour_steps):
        indices[1] = pour_steps[0]
        after = np.flatnonzero(~pouring[pour_steps[0]:])
        if len(after):
            indices[2] = pour_steps[0] + after[0]
    times = np.where(indices >= 0, t[np.clip(indices, 0, None)], np.nan)
    return KeyEvents(EVENT_NAMES, indices, times, np.full(3, np.nan))


def event_time_errors(detected: KeyEvents, truth: KeyEvents) -> np.ndarray:
    """|t_detected - t_true| per event [s]; NaN where either side is missing."""
    return np.abs(np.asarray(detected.times) - np.asarray(truth.times))


def resolve_phase_ids(phases: Sequence, phase_names: Sequence[str] | None) -> list[int]:
    """Phase ids from names or ids. Names are looked up in ``phase_names`` (e.g. a dataset's
    ``attrs["phase_names"]``), else among the simulator expert's phases (``Phase`` enum)."""
    if phase_names is None and any(isinstance(p, str) for p in phases):
        phase_names = simulator_phase_names()
    ids = []
    for phase in phases:
        if isinstance(phase, str):
            if not phase_names or phase not in phase_names:
                raise ValueError(f"phase {phase!r} is not among the dataset's phase names "
                                 f"{list(phase_names or [])}")
            ids.append(list(phase_names).index(phase))
        else:
            ids.append(int(phase))
    return ids


def simulator_phase_names() -> list[str]:
    """Names of the scripted expert's phases, indexed by their id in ``data/phase``."""
    from diffpour.sim.expert import Phase

    names = [""] * (max(int(p) for p in Phase) + 1)
    for phase in Phase:
        names[int(phase)] = phase.name
    return names
