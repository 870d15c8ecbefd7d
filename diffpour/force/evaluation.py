"""Scores of the force analysis against a simulated dataset's ground truth.

- :func:`segmentation_errors`: event-time errors of a detector over episodes;
- :func:`payload_errors`: the held mass from the residual joint torque (and, for comparison,
  from the estimated wrench) against the true mass during the pour;
- :func:`progress_errors`: both arms' held mass, the poured fraction and rho from
  :mod:`diffpour.force.progress` against the simulator's grain counts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from diffpour.common.schema import ARMS, arm_joint_slice
from diffpour.force.ground_truth import (
    container_mass,
    event_time_errors,
    grasp_index,
    ground_truth_events,
    resolve_phase_ids,
    true_held_mass,
    true_poured_fraction,
)
from diffpour.force.payload import estimate_held_mass
from diffpour.force.progress import ProgressConfig, pour_progress
from diffpour.force.segmentation import SegmentationConfig, segment_episode
from diffpour.force.wrench import mass_from_wrench, mass_increment_indices, mass_table_from_wrench


def truth_events_of(replay_buffer, episode: dict, idle_phases: Sequence, pour_phases: Sequence):
    """Ground-truth events of an episode from its ``phase`` labels (names or ids)."""
    names = replay_buffer.attrs.get("phase_names")
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    return ground_truth_events(episode["phase"], t - t[0],
                               resolve_phase_ids(idle_phases, names),
                               resolve_phase_ids(pour_phases, names))


def segmentation_errors(replay_buffer, cfg: SegmentationConfig, method: str,
                        idle_phases: Sequence, pour_phases: Sequence,
                        episodes: Sequence[int] | None = None) -> np.ndarray:
    """|t_detected - t_true| (E, 3) [s] per episode and event; NaN where one is missing."""
    if "phase" not in replay_buffer:
        raise ValueError("segmentation_errors needs ground-truth 'data/phase' in the dataset")
    chosen = range(replay_buffer.n_episodes) if episodes is None else episodes
    errors = []
    for i in chosen:
        episode = replay_buffer.get_episode(i, keys=["joint_torque", "timestamp", "phase"])
        seg = segment_episode(episode, cfg, method, i)
        errors.append(event_time_errors(seg.events,
                                        truth_events_of(replay_buffer, episode, idle_phases,
                                                        pour_phases)))
    return np.array(errors).reshape(-1, 3)


@dataclass
class PayloadScore:
    """Errors of one episode's pour (all relative errors as fractions)."""

    held_mass_error: float  # mean |m_est - m_true| / m_true, held mass (container + grains)
    grain_mass_error: float  # mean |g_est - g_true| / g_true where g_true >= min_fill share
    grain_mass_error_of_fill: float  # mean |g_est - g_true| / initial fill
    increment_error: float  # Table 5.1 style: dm over equal true-mass increments
    wrench_held_mass_error: float  # the same as held_mass_error from the estimated wrench
    wrench_increment_error: float  # Table 5.1 style from the estimated wrench
    n_steps: int


def payload_errors(replay_buffer, episode_index: int, idle_phases: Sequence,
                   pour_phases: Sequence, arm: str = "left", mode: str = "free_com",
                   window: int = 5, increment_kg: float = 0.02,
                   min_fill_share: float = 0.1,
                   velocity_compensation: bool = False) -> PayloadScore | None:
    """Payload estimate from joint torques vs the true held mass during the pour (between the
    ground-truth pour start and pour end); None if the episode has no usable ground truth.

    ``velocity_compensation`` first removes a per-joint speed-proportional torque fitted on the
    episode's own steps before the grasp (no payload then)."""
    episode = replay_buffer.get_episode(episode_index)
    truth = truth_events_of(replay_buffer, episode, idle_phases, pour_phases)
    held = true_held_mass(episode, replay_buffer.attrs, episode_index, arm)
    if held is None or not truth.found[1:].all():
        return None
    start, stop = int(truth.indices[1]), int(truth.indices[2])
    pour = np.arange(start, stop)
    pour = pour[held[pour] > 0]
    if len(pour) < 2:
        return None
    estimate = _held_mass_estimate(episode, arm, mode, window, velocity_compensation)
    empty = container_mass(replay_buffer.attrs)
    fill = float(held[pour[0]] - empty)
    grains = held - empty
    grains_est = estimate - empty
    valid = pour[np.isfinite(estimate[pour])]
    seen = valid[grains[valid] >= min_fill_share * fill]
    score = {
        "held_mass_error": _mean_rel(estimate[valid], held[valid]),
        "grain_mass_error": _mean_rel(grains_est[seen], grains[seen]),
        "grain_mass_error_of_fill": float(np.mean(np.abs(grains_est[valid] - grains[valid]))
                                          / fill) if len(valid) and fill > 0 else np.nan,
    }
    samples = mass_increment_indices(held, increment_kg, start=int(pour[0]),
                                     stop=int(pour[-1]) + 1)
    score["increment_error"] = _increment_error(estimate, held, samples)
    if "ee_wrench" in episode:
        wrench_mass = mass_from_wrench(episode["ee_wrench"], arm)
        score["wrench_held_mass_error"] = _mean_rel(wrench_mass[pour], held[pour])
        score["wrench_increment_error"] = (
            mass_table_from_wrench(episode["ee_wrench"], samples, held, arm).mean_error_pct
            / 100.0 if len(samples) >= 2 else np.nan)
    else:
        score["wrench_held_mass_error"] = score["wrench_increment_error"] = np.nan
    return PayloadScore(n_steps=len(valid), **score)


def _held_mass_estimate(episode: dict, arm: str, mode: str, window: int,
                        velocity_compensation: bool) -> np.ndarray:
    unloaded = None
    if velocity_compensation:
        unloaded = np.arange(len(episode["robot_state"])) < grasp_index(episode, arm)
    return estimate_held_mass(episode["robot_state"], episode["joint_torque"], arm,
                              timestamps=episode["timestamp"], unloaded=unloaded, mode=mode,
                              window=window).mass


def _mean_rel(estimate: np.ndarray, truth: np.ndarray) -> float:
    if len(truth) == 0:
        return float("nan")
    return float(np.mean(np.abs(estimate - truth) / np.abs(truth)))


def _increment_error(estimate: np.ndarray, truth: np.ndarray, samples: np.ndarray) -> float:
    """Mean relative error of the mass change between successive samples."""
    if len(samples) < 2:
        return float("nan")
    est = np.abs(np.diff(estimate[samples]))
    true = np.abs(np.diff(truth[samples]))
    ok = np.isfinite(est) & (true > 0)
    return float(np.mean(np.abs(est[ok] - true[ok]) / true[ok])) if ok.any() else float("nan")


# Joint speed [rad/s] below which an arm counts as holding its container still.
STILL_SPEED = 0.01


@dataclass
class ProgressScore:
    """Errors of one episode's progress estimate (relative errors and rho as fractions)."""

    held_mass_error_pour: tuple[float, float]  # left, right: mean |m - m_true| / m_true
    held_mass_error_still: tuple[float, float]  # the same where the arm holds still
    measured_share_pour: tuple[float, float]  # share of the pour's steps that measure
    poured_fraction_mae: float  # mean |f - f_true| during the pour
    poured_fraction_mae_held: float  # the same from the lift to the episode's end
    rho_mae: float  # mean |rho - rho_true| while the left arm holds, after the reference
    rho_mae_wrench: float  # the same for rho from the estimated wrench |F| / g
    fill_error: float  # |fill - fill_true| / fill_true
    n_pour_steps: int


def progress_config_for(replay_buffer, cfg=None, **overrides) -> ProgressConfig:
    """``cfg`` (a mapping, e.g. conf/segment.yaml's ``progress``) with the container masses
    the dataset records."""
    attrs = replay_buffer.attrs
    masses = {f"{c}_container_mass": container_mass(attrs, c) for c in ("source", "target")}
    return ProgressConfig.from_mapping(cfg, **{**masses, **overrides})


def progress_errors(replay_buffer, episode_index: int, cfg: ProgressConfig,
                    idle_phases: Sequence, pour_phases: Sequence) -> ProgressScore | None:
    """The progress estimate against the simulator's ground truth; None without grain
    counts, grain mass or a pour in the phase labels."""
    episode = replay_buffer.get_episode(episode_index)
    attrs = replay_buffer.attrs
    truth = truth_events_of(replay_buffer, episode, idle_phases, pour_phases)
    held = [true_held_mass(episode, attrs, episode_index, arm) for arm in ARMS]
    fraction = true_poured_fraction(episode)
    if held[0] is None or held[1] is None or fraction is None or not truth.found[1:].all():
        return None
    pour = np.zeros(len(fraction), dtype=bool)
    pour[int(truth.indices[1]):int(truth.indices[2])] = True
    progress = pour_progress(episode, cfg)
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    state = np.asarray(episode["robot_state"], dtype=np.float64)
    errors = {"held_mass_error_pour": [], "held_mass_error_still": [],
              "measured_share_pour": []}
    for k, arm in enumerate(ARMS):
        speed = np.abs(np.gradient(state[:, arm_joint_slice(arm)], t, axis=0)).max(axis=1)
        holds = held[k] > 0
        estimate = progress.held_mass[:, k]
        errors["held_mass_error_pour"].append(_mean_rel(estimate[pour & holds],
                                                        held[k][pour & holds]))
        still = holds & (speed < STILL_SPEED)
        errors["held_mass_error_still"].append(_mean_rel(estimate[still], held[k][still]))
        errors["measured_share_pour"].append(float(np.mean(progress.measured[pour & holds, k]))
                                             if np.any(pour & holds) else float("nan"))
    lifted = np.flatnonzero(held[0] > 0)
    after_lift = np.arange(len(fraction)) >= (lifted[0] if len(lifted) else len(fraction))
    fill_true = float(held[0][lifted[0]] - container_mass(attrs, "source")) if len(
        lifted) else float("nan")
    rho_true = held[0] / (container_mass(attrs, "source") + fill_true)
    rho_steps = (held[0] > 0) & np.isfinite(progress.rho)
    rho_wrench = _wrench_rho(episode, progress)
    return ProgressScore(
        held_mass_error_pour=tuple(errors["held_mass_error_pour"]),
        held_mass_error_still=tuple(errors["held_mass_error_still"]),
        measured_share_pour=tuple(errors["measured_share_pour"]),
        poured_fraction_mae=float(np.mean(np.abs(progress.poured_fraction[pour]
                                                 - fraction[pour]))),
        poured_fraction_mae_held=float(np.mean(np.abs(progress.poured_fraction[after_lift]
                                                      - fraction[after_lift]))),
        rho_mae=_mean_abs(progress.rho[rho_steps] - rho_true[rho_steps]),
        rho_mae_wrench=_mean_abs(rho_wrench[rho_steps] - rho_true[rho_steps]),
        fill_error=abs(progress.fill_mass - fill_true) / fill_true,
        n_pour_steps=int(pour.sum()),
    )


def _wrench_rho(episode: dict, progress) -> np.ndarray:
    """rho from the estimated wrench |F| / g with the same reference steps as the torque's
    (NaN without a wrench or a reference)."""
    n = len(progress.rho)
    if "ee_wrench" not in episode or progress.reference is None:
        return np.full(n, np.nan)
    mass = mass_from_wrench(episode["ee_wrench"], "left")
    start, stop = progress.reference
    return mass / np.median(mass[start:stop])


def _mean_abs(x: np.ndarray) -> float:
    return float(np.mean(np.abs(x))) if len(x) else float("nan")
