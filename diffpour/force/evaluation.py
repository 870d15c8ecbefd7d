"""Scores of the force analysis against a simulated dataset's ground truth.

- :func:`segmentation_errors`: event-time errors of a detector over episodes;
- :func:`payload_errors`: the held mass from the residual joint torque (and, for comparison,
  from the estimated wrench) against the true mass during the pour;
- :func:`progress_errors`: both arms' held mass, the poured fraction and rho from
  :mod:`diffpour.force.progress` against the simulator's grain counts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
from diffpour.force.progress import ProgressConfig, pour_progress, servo_settings
from diffpour.force.segmentation import SegmentationConfig, episode_keys, segment_episode
from diffpour.force.wrench import (
    mass_from_wrench,
    mass_increment_indices,
    mass_table_from_wrench,
    pouring_ratio,
)
from diffpour.sim.collect import TORQUE_RECORDING_KEY


def truth_events_of(replay_buffer, episode: dict, idle_phases: Sequence, pour_phases: Sequence):
    """Ground-truth events of an episode from its ``phase`` labels (names or ids)."""
    names = replay_buffer.attrs.get("phase_names")
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    return ground_truth_events(episode["phase"], t - t[0],
                               resolve_phase_ids(idle_phases, names),
                               resolve_phase_ids(pour_phases, names))


def segmentation_errors(replay_buffer, cfg: SegmentationConfig, method: str,
                        idle_phases: Sequence, pour_phases: Sequence,
                        episodes: Sequence[int] | None = None,
                        progress: Mapping | None = None) -> np.ndarray:
    """|t_detected - t_true| (E, 3) [s] per episode and event; NaN where one is missing.

    ``progress``: conf/segment.yaml's ``progress`` block, for method progress (completed by
    what the dataset records, :func:`progress_config_for`)."""
    if "phase" not in replay_buffer:
        raise ValueError("segmentation_errors needs ground-truth 'data/phase' in the dataset")
    chosen = range(replay_buffer.n_episodes) if episodes is None else episodes
    tracker = progress_config_for(replay_buffer, progress) if method == "progress" else None
    keys = [k for k in episode_keys(method) + ["phase"] if k in replay_buffer]
    errors = []
    for i in chosen:
        episode = replay_buffer.get_episode(i, keys=keys)
        seg = segment_episode(episode, cfg, method, i, tracker)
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
# The estimate the library had before the progress tracker: the gravity residual through the
# TCP's Jacobian, a point mass over a centred 5-step window (bench_force_payload.py's "point").
TODAY = {"mode": "point", "window": 5}


@dataclass
class HeldMassErrors:
    """Mean relative errors of a held-mass estimate (T, 2) [left, right], as fractions."""

    pour: tuple[float, float]  # between the true pour start and end, where the arm holds
    still: tuple[float, float]  # wherever the arm holds its container still
    grain_pour: float  # left: grains (held - empty source) where >= 10 % of the fill is left


@dataclass
class ProgressScore:
    """Errors of one episode's progress estimate, and of today's estimate for comparison."""

    held_mass: HeldMassErrors
    today: HeldMassErrors  # the TODAY estimate on the same steps
    wrench_held_mass_pour: float  # the left's held mass from the estimated wrench |F| / g
    measured_share_pour: tuple[float, float]  # share of the pour's steps that measure
    poured_fraction_mae: float  # mean |f - f_true| during the pour
    poured_fraction_mae_held: float  # the same from the lift to the episode's end
    rho_mae: float  # mean |rho - rho_true| while the left arm holds, after the reference
    rho_mae_wrench: float  # the same for rho from the estimated wrench |F| / g
    fill_error: float  # |fill - fill_true| / fill_true
    n_pour_steps: int


def progress_config_for(replay_buffer, cfg=None, **overrides) -> ProgressConfig:
    """``cfg`` (a mapping, e.g. conf/segment.yaml's ``progress``) with what the dataset
    records (the container masses; the servo settings of a simulated collection, which the
    replay must match), then ``overrides``."""
    attrs = replay_buffer.attrs
    recorded = {f"{c}_container_mass": container_mass(attrs, c) for c in ("source", "target")}
    servo = attrs.get(TORQUE_RECORDING_KEY)
    if servo is not None:
        recorded.update(servo_settings(servo))
    return ProgressConfig.from_mapping(cfg, **{**recorded, **overrides})


def held_mass_errors(estimate: np.ndarray, held: Sequence[np.ndarray], pour: np.ndarray,
                     still: Sequence[np.ndarray], source_mass: float) -> HeldMassErrors:
    """Errors of a held-mass estimate (T, 2) against the true held masses of both arms."""
    pour_errors, still_errors = [], []
    for k in range(len(ARMS)):
        holds = (held[k] > 0) & np.isfinite(estimate[:, k])
        pour_errors.append(_mean_rel(estimate[pour & holds, k], held[k][pour & holds]))
        steady = still[k] & holds
        still_errors.append(_mean_rel(estimate[steady, k], held[k][steady]))
    grains = held[0] - source_mass
    on_pour = pour & (held[0] > 0)
    fill = float(grains[on_pour][0]) if on_pour.any() else float("nan")
    seen = on_pour & (grains >= 0.1 * fill) & np.isfinite(estimate[:, 0])
    grain_error = _mean_rel(estimate[seen, 0] - source_mass, grains[seen])
    return HeldMassErrors(tuple(pour_errors), tuple(still_errors), grain_error)


def progress_errors(replay_buffer, episode_index: int, cfg: ProgressConfig,
                    idle_phases: Sequence, pour_phases: Sequence) -> ProgressScore | None:
    """The progress estimate against the simulator's ground truth, with today's estimate
    scored on the same steps; None without grain counts, grain mass or a pour in the phase
    labels."""
    episode = replay_buffer.get_episode(episode_index)
    attrs = replay_buffer.attrs
    truth = truth_events_of(replay_buffer, episode, idle_phases, pour_phases)
    held = [true_held_mass(episode, attrs, episode_index, arm) for arm in ARMS]
    fraction = true_poured_fraction(episode)
    if held[0] is None or held[1] is None or fraction is None or not truth.found[1:].all():
        return None
    pour = np.zeros(len(fraction), dtype=bool)
    pour[int(truth.indices[1]):int(truth.indices[2])] = True
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    state = np.asarray(episode["robot_state"], dtype=np.float64)
    still = [(held[k] > 0) & (np.abs(np.gradient(state[:, arm_joint_slice(arm)], t, axis=0))
                              .max(axis=1) < STILL_SPEED) for k, arm in enumerate(ARMS)]
    source_mass = container_mass(attrs, "source")
    progress = pour_progress(episode, cfg)
    today = np.stack([estimate_held_mass(state, episode["joint_torque"], arm, **TODAY).mass
                      for arm in ARMS], axis=1)
    measured = [float(np.mean(progress.measured[pour & (held[k] > 0), k]))
                if np.any(pour & (held[k] > 0)) else float("nan") for k in range(len(ARMS))]
    lifted = np.flatnonzero(held[0] > 0)
    after_lift = np.arange(len(fraction)) >= (lifted[0] if len(lifted) else len(fraction))
    fill_true = float(held[0][lifted[0]] - source_mass) if len(lifted) else float("nan")
    rho_true = pouring_ratio(held[0], source_mass, fill_true)
    rho_steps = (held[0] > 0) & np.isfinite(progress.rho)
    wrench = (mass_from_wrench(episode["ee_wrench"], "left") if "ee_wrench" in episode
              else np.full(len(fraction), np.nan))
    # the wrench's own fill, measured on the tracker's reference steps
    rho_wrench = (pouring_ratio(wrench, source_mass,
                                np.median(wrench[slice(*progress.reference)]) - source_mass)
                  if progress.reference is not None else np.full(len(fraction), np.nan))
    left_pour = pour & (held[0] > 0)
    return ProgressScore(
        held_mass=held_mass_errors(progress.held_mass, held, pour, still, source_mass),
        today=held_mass_errors(today, held, pour, still, source_mass),
        wrench_held_mass_pour=_mean_rel(wrench[left_pour], held[0][left_pour]),
        measured_share_pour=tuple(measured),
        poured_fraction_mae=_mean_abs(progress.poured_fraction[pour] - fraction[pour]),
        poured_fraction_mae_held=_mean_abs(progress.poured_fraction[after_lift]
                                           - fraction[after_lift]),
        rho_mae=_mean_abs(progress.rho[rho_steps] - rho_true[rho_steps]),
        rho_mae_wrench=_mean_abs(rho_wrench[rho_steps] - rho_true[rho_steps]),
        fill_error=abs(progress.fill_mass - fill_true) / fill_true,
        n_pour_steps=int(pour.sum()),
    )


def _mean_abs(x: np.ndarray) -> float:
    return float(np.mean(np.abs(x))) if len(x) else float("nan")
