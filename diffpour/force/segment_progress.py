"""Key events from the pour's progress (segmentation ``method: progress``; offline).

The torque-peak detectors (:mod:`diffpour.force.segmentation`) look for transients; here the
joint torques first say *what* happened, through :class:`diffpour.force.progress.ProgressTracker`
(the poured fraction from both arms' held masses), and the pouring arm's joint positions say
*when* it began: every key event of a demonstration starts a motion of the pouring arm after a
rest (the expert reaches for the source, tilts it, turns it upright). So:

- motion onset: the pouring arm's first start from rest;
- pour start: the last start from rest at most ``pour_lookback_s`` before the poured fraction
  reaches ``start_fraction`` (the tilt that made the grains flow);
- pour end: the first start from rest after the fraction reaches ``end_fraction`` of its final
  value (the arm waits, still, until the source is empty, then turns it upright).

A start from rest is a step after at least ``min_rest_s`` of steps at which the arm's fastest
joint moves slower than ``rest_speed``. The pour end needs the fraction's final value, so the
detector is offline (labels for recorded demonstrations); the other two events are causal.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from diffpour.common.schema import arm_joint_slice
from diffpour.force.progress import ProgressConfig, pour_progress


def motion_starts(q: np.ndarray, timestamps: np.ndarray, rest_speed: float,
                  min_rest_steps: int) -> np.ndarray:
    """Steps at which the arm (joint positions (T, J)) starts to move after a rest.

    The motion of step k is the one towards step k + 1 (the action taken at k), so the event
    falls on the phase's first step. A rest cut by the episode's start counts whatever its
    length (an episode begins at rest)."""
    q = np.asarray(q, dtype=np.float64)
    if len(q) < 2:
        return np.zeros(0, dtype=np.int64)
    speed = np.abs(np.diff(q, axis=0)).max(axis=1) / np.maximum(np.diff(timestamps), 1e-9)
    moving = speed > rest_speed
    starts = []
    rest = 0
    for k, move in enumerate(moving):
        if move and (rest >= min_rest_steps or rest == k):
            starts.append(k)
        rest = 0 if move else rest + 1
    return np.array(starts, dtype=np.int64)


def events_from_progress(q: np.ndarray, poured_fraction: np.ndarray, timestamps: np.ndarray,
                         cfg) -> np.ndarray:
    """Indices (3,) of motion onset, pour start and pour end; -1 where not found.

    ``q``: the pouring arm's joint positions (T, 7); ``cfg``: a SegmentationConfig."""
    t = np.asarray(timestamps, dtype=np.float64)
    fraction = np.asarray(poured_fraction, dtype=np.float64)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else cfg.default_dt
    starts = motion_starts(q, t, cfg.rest_speed, int(round(cfg.min_rest_s / dt)))
    events = np.full(3, -1, dtype=np.int64)
    if len(starts):
        events[0] = starts[0]
    flowing = np.flatnonzero(fraction >= cfg.start_fraction)
    if len(flowing):
        flow = flowing[0]
        # the tilt starts before the grains flow (the expert tilts briskly to ~55 deg first)
        tilt = starts[(starts <= flow) & (t[starts] >= t[flow] - cfg.pour_lookback_s)]
        events[1] = tilt[-1] if len(tilt) else flow
        full = np.flatnonzero(fraction >= cfg.end_fraction * fraction.max())
        after = starts[starts > max(full[0], events[1])]
        if len(after):
            events[2] = after[0]
    return events


def progress_events(episode: Mapping[str, np.ndarray], cfg,
                    progress: ProgressConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(event indices (3,), poured fraction (T,)) of one episode (``robot_state``,
    ``joint_torque``, ``action``, ``timestamp``); the tracker runs over the whole episode."""
    estimate = pour_progress(episode, progress)
    # the left arm: the tracker's pouring arm (its fill is the left's held mass)
    q = np.asarray(episode["robot_state"], dtype=np.float64)[:, arm_joint_slice("left")]
    t = np.asarray(episode["timestamp"], dtype=np.float64)
    return events_from_progress(q, estimate.poured_fraction, t, cfg), estimate.poured_fraction
