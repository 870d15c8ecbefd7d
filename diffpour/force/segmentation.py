"""Key-event segmentation of a pouring demonstration from joint torques (thesis section 5.1).

The thesis finds three key events in the seventh joint's torque of the pouring arm — motion
onset, pour start and pour end — as its three most prominent peaks, and notes that several
joints reach extrema at the same instants. Both detectors are here:

- :func:`detect_key_events`: one joint (default joint 7 of the left arm, which pours in this
  project). The torque is smoothed, extrema are found with ``scipy.signal.find_peaks`` using a
  prominence threshold (relative to the signal's range) and a minimum spacing, and the
  ``n_events`` most prominent ones, put in time order, are the events.
- :func:`detect_key_events_multi_joint`: extrema of every selected joint, each normalized by its
  own range, are grouped when they fall within ``sync_tolerance_s`` of each other; a group
  counts when at least ``min_joints`` joints take part, and the groups with the largest summed
  prominence are the events.
- method ``progress`` (:mod:`diffpour.force.segment_progress`): the poured fraction that
  :mod:`diffpour.force.progress` estimates from the torques, timed by the pouring arm's
  starts from rest.

The phases between events are returned as labels (0 before the first event, ...). Events a
detector cannot find are reported as index -1 / time NaN, never invented.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks, peak_widths, savgol_filter

from diffpour.common.schema import COMMAND_OFFSET, N_ARM_JOINTS, arm_joint_slice, joint_column

EVENT_NAMES = ("motion_onset", "pour_start", "pour_end")
PHASE_NAMES = ("before_motion", "transport", "pouring", "after_pour")
# progress: diffpour.force.segment_progress (the poured fraction and the arm's rests)
METHODS = ("joint", "multi_joint", "progress")


@dataclass
class SegmentationConfig:
    """Parameters of the detectors (conf/segment.yaml holds the same keys)."""

    arm: str = "left"  # the pouring arm
    joint: int = 7  # 1-based joint whose torque the single-joint detector reads
    joints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)  # joints of the multi-joint detector
    smoothing: str = "savgol"  # savgol | gaussian | none
    smoothing_window_s: float = 0.7
    signal: str = "torque"  # torque (extrema of the torque) | rate (peaks of |d torque/dt|)
    polarity: str = "both"  # both | max | min: which extrema of the torque count
    prominence: float = 0.1  # fraction of the smoothed signal's 1..99 % range
    min_prominence: float = 0.05  # absolute floor in signal units (Nm, or Nm/s for rate)
    min_distance_s: float = 1.0  # smallest spacing between two events
    n_events: int = 3
    selection: str = "prominence"  # prominence | first_then_prominence (see _select)
    timing: str = "peak"  # peak (the extremum) | rise (half-way up its flank)
    sync_tolerance_s: float = 0.5  # multi-joint: extrema this close count as simultaneous
    min_joints: int = 2  # multi-joint: joints that must share an extremum
    default_dt: float = 0.1  # step length when an episode has no timestamps [s]
    # method progress (diffpour.force.segment_progress)
    rest_speed: float = 0.01  # [rad/s] the pouring arm's fastest joint at rest
    min_rest_s: float = 0.3  # a start from rest follows at least this long a rest
    start_fraction: float = 0.1  # poured fraction at which the grains flow
    end_fraction: float = 0.98  # of the final poured fraction: the source is empty
    pour_lookback_s: float = 8.0  # the tilt starts at most this long before the flow

    def __post_init__(self) -> None:
        self.joints = tuple(int(j) for j in self.joints)
        joint_column(self.arm, self.joint)  # validates arm and joint
        for j in self.joints:
            joint_column(self.arm, j)
        choices = {
            "smoothing": ("savgol", "gaussian", "none"),
            "signal": ("torque", "rate"),
            "polarity": ("both", "max", "min"),
            "selection": ("prominence", "first_then_prominence"),
            "timing": ("peak", "rise"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"segmentation config {name!r} must be one of {allowed}, "
                    f"found {getattr(self, name)!r}"
                )
        for name in ("smoothing_window_s", "min_distance_s", "sync_tolerance_s",
                     "min_prominence", "rest_speed", "min_rest_s", "pour_lookback_s"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"segmentation config {name!r} must be >= 0, "
                                 f"found {getattr(self, name)!r}")
        if self.default_dt <= 0:
            raise ValueError(f"segmentation config 'default_dt' must be > 0 [s], "
                             f"found {self.default_dt!r}")
        if not 0 <= self.prominence < 1:
            raise ValueError(f"segmentation config 'prominence' is a fraction of the signal "
                             f"range in [0, 1), found {self.prominence!r}")
        for name in ("start_fraction", "end_fraction"):
            if not 0 < float(getattr(self, name)) <= 1:
                raise ValueError(f"segmentation config {name!r} must be in (0, 1], "
                                 f"found {getattr(self, name)!r}")
        if self.n_events < 1 or self.min_joints < 1:
            raise ValueError("segmentation config 'n_events' and 'min_joints' must be >= 1, "
                             f"found {self.n_events!r} and {self.min_joints!r}")

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> SegmentationConfig:
        """Build from a dict / OmegaConf node, refusing unknown keys (typos)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"unknown segmentation config keys {unknown}; known: {sorted(known)}")
        values = dict(cfg)
        if "joints" in values:
            values["joints"] = tuple(values["joints"])
        return cls(**values)


@dataclass
class KeyEvents:
    """Detected (or ground-truth) events of one episode; missing ones are -1 / NaN."""

    names: tuple[str, ...]
    indices: np.ndarray  # int64 (n,)
    times: np.ndarray  # float64 (n,) [s]
    scores: np.ndarray  # float64 (n,): prominence (relative) of each event, NaN if missing
    joints: list[list[int]] = field(default_factory=list)  # multi-joint: joints per event

    @property
    def found(self) -> np.ndarray:
        return self.indices >= 0

    def to_dict(self) -> dict:
        out = {}
        for k, name in enumerate(self.names):
            found = bool(self.indices[k] >= 0)
            out[name] = {
                "index": int(self.indices[k]) if found else None,
                "time": float(self.times[k]) if found else None,
                "score": float(self.scores[k]) if found and np.isfinite(self.scores[k]) else None,
            }
            if self.joints:
                out[name]["joints"] = [int(j) for j in self.joints[k]]
        return out


@dataclass
class EpisodeSegmentation:
    """Events, phase labels and the smoothed signal of one episode."""

    episode: int
    method: str
    events: KeyEvents
    phase_labels: np.ndarray  # int (T,): 0 before the first event, k after the k-th
    timestamps: np.ndarray  # float (T,)
    signal: np.ndarray  # what the detector saw: smoothed torque (T,) or (T, J); progress:
    # the poured fraction (T,)

    def to_dict(self) -> dict:
        phases = []
        bounds = [0] + [int(i) for i in self.events.indices if i >= 0] + [len(self.phase_labels)]
        names = phase_names(len(self.events.names))
        for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
            if stop <= start:
                continue
            label = int(self.phase_labels[start])
            phases.append({
                "phase": names[label] if label < len(names) else f"phase_{label}",
                "start_index": start,
                "stop_index": stop,
                "start_time": float(self.timestamps[start]),
                "stop_time": float(self.timestamps[stop - 1]),
            })
        return {
            "episode": int(self.episode),
            "method": self.method,
            "n_steps": int(len(self.phase_labels)),
            "events": self.events.to_dict(),
            "phases": phases,
        }


def phase_names(n_events: int) -> tuple[str, ...]:
    """Names of the n_events + 1 phases; the thesis's names when there are three events."""
    if n_events == len(EVENT_NAMES):
        return PHASE_NAMES
    return tuple(f"phase_{k}" for k in range(n_events + 1))


def event_names(n_events: int) -> tuple[str, ...]:
    if n_events == len(EVENT_NAMES):
        return EVENT_NAMES
    return tuple(f"event_{k}" for k in range(n_events))


def episode_timestamps(episode: Mapping[str, np.ndarray], n_steps: int, default_dt: float):
    """The episode's timestamps relative to its first step, or a uniform grid."""
    if "timestamp" in episode:
        t = np.asarray(episode["timestamp"], dtype=np.float64).reshape(-1)
        if len(t) != n_steps:
            raise ValueError(f"episode key 'timestamp' has {len(t)} steps, expected {n_steps}")
        return t - t[0]
    return np.arange(n_steps, dtype=np.float64) * default_dt


def _median_dt(timestamps: np.ndarray, default_dt: float) -> float:
    if len(timestamps) < 2:
        return default_dt
    dt = float(np.median(np.diff(timestamps)))
    return dt if dt > 0 else default_dt


def smooth_signal(x: np.ndarray, dt: float, method: str, window_s: float) -> np.ndarray:
    """Smooth along time (axis 0); the window is given in seconds."""
    x = np.asarray(x, dtype=np.float64)
    steps = int(round(window_s / dt))
    if method == "none" or steps < 3 or len(x) < 3:
        return x.copy()
    if method == "gaussian":
        # the window spans +-2 sigma
        return gaussian_filter1d(x, sigma=steps / 4.0, axis=0, mode="nearest")
    window = min(steps | 1, len(x) if len(x) % 2 else len(x) - 1)
    if window < 3:
        return x.copy()
    return savgol_filter(x, window_length=window, polyorder=2, axis=0, mode="interp")


def _robust_range(x: np.ndarray) -> float:
    lo, hi = np.percentile(x, [1.0, 99.0])
    return float(hi - lo)


def find_extrema(
    x: np.ndarray, prominence: float, distance: int, polarity: str = "both",
    timing: str = "peak",
) -> tuple[np.ndarray, np.ndarray]:
    """Indices and absolute prominences of the maxima/minima of a 1-d signal.

    ``prominence`` and ``distance`` (steps, >= 1) are passed to ``find_peaks``; with
    ``polarity='both'`` maxima and minima are pooled, and of two extrema closer than
    ``distance`` only the more prominent one is kept. ``timing='rise'`` reports each extremum
    where its rising flank crosses half its prominence (when the change began, rather than
    when it culminated).
    """
    x = np.asarray(x, dtype=np.float64)
    distance = max(int(distance), 1)
    found, rise = [], {}
    for sign, wanted in ((1.0, ("both", "max")), (-1.0, ("both", "min"))):
        if polarity not in wanted:
            continue
        peaks, props = find_peaks(sign * x, prominence=max(prominence, 1e-12), distance=distance)
        found += list(zip(peaks.tolist(), props["prominences"].tolist(), strict=True))
        if timing == "rise" and len(peaks):
            left = peak_widths(sign * x, peaks, rel_height=0.5, prominence_data=(
                props["prominences"], props["left_bases"], props["right_bases"]))[2]
            rise.update({int(p): int(np.ceil(li)) for p, li in zip(peaks, left, strict=True)})
    kept = _keep_separated(found, distance)
    idx = np.array([rise.get(i, i) for i, _ in kept], dtype=np.int64)
    prom = np.array([p for _, p in kept], dtype=np.float64)
    order = np.argsort(idx)
    return idx[order], prom[order]


def _keep_separated(candidates: list[tuple[int, float]], distance: int) -> list[tuple[int, float]]:
    """Greedy by score: keep a candidate unless a better one lies closer than ``distance``."""
    kept: list[tuple[int, float]] = []
    for index, score in sorted(candidates, key=lambda c: -c[1]):
        if all(abs(index - other) >= distance for other, _ in kept):
            kept.append((index, score))
    return kept


def _detector_signal(torque: np.ndarray, dt: float, cfg: SegmentationConfig) -> np.ndarray:
    smoothed = smooth_signal(torque, dt, cfg.smoothing, cfg.smoothing_window_s)
    if cfg.signal == "rate":
        return np.abs(np.gradient(smoothed, dt, axis=0))
    return smoothed


def _select(candidates: list[tuple[int, float]], n_events: int, selection: str) -> list[int]:
    """Positions (into ``candidates``) of the chosen events, in time order.

    prominence: the n_events most prominent (the thesis's three prominent peaks).
    first_then_prominence: the earliest candidate is the first event (motion onset shows as the
    first departure from rest, not necessarily a large one), the rest are the most prominent
    of the later candidates.
    """
    by_score = sorted(range(len(candidates)), key=lambda k: -candidates[k][1])
    if selection == "prominence" or not candidates:
        chosen = by_score[:n_events]
    else:
        first = min(range(len(candidates)), key=lambda k: candidates[k][0])
        later = [k for k in by_score if candidates[k][0] > candidates[first][0]]
        chosen = [first] + later[: n_events - 1]
    return sorted(chosen, key=lambda k: candidates[k][0])


def _events_from_candidates(
    candidates: list[tuple[int, float]],
    timestamps: np.ndarray,
    n_events: int,
    joints: list[list[int]] | None = None,
    selection: str = "prominence",
) -> KeyEvents:
    """The chosen candidates in time order; unfilled slots are missing."""
    chosen = _select(candidates, n_events, selection)
    indices = np.full(n_events, -1, dtype=np.int64)
    times = np.full(n_events, np.nan)
    scores = np.full(n_events, np.nan)
    event_joints: list[list[int]] = [[] for _ in range(n_events)]
    for slot, k in enumerate(chosen):
        indices[slot] = candidates[k][0]
        times[slot] = timestamps[candidates[k][0]]
        scores[slot] = candidates[k][1]
        if joints is not None:
            event_joints[slot] = joints[k]
    return KeyEvents(event_names(n_events), indices, times, scores,
                     event_joints if joints is not None else [])


def detect_key_events(
    torque: np.ndarray, timestamps: np.ndarray | None = None, cfg: SegmentationConfig | None = None
) -> KeyEvents:
    """Key events from one joint's torque (T,): the ``n_events`` most prominent extrema."""
    cfg = cfg or SegmentationConfig()
    torque = np.asarray(torque, dtype=np.float64).reshape(-1)
    t = (np.arange(len(torque)) * cfg.default_dt if timestamps is None
         else np.asarray(timestamps, dtype=np.float64))
    dt = _median_dt(t, cfg.default_dt)
    signal = _detector_signal(torque, dt, cfg)
    scale = _robust_range(signal) if len(signal) else 0.0
    if scale <= 0:
        return _events_from_candidates([], t, cfg.n_events)
    polarity = "max" if cfg.signal == "rate" else cfg.polarity
    distance = max(int(round(cfg.min_distance_s / dt)), 1)
    threshold = max(cfg.prominence * scale, cfg.min_prominence)
    idx, prom = find_extrema(signal, threshold, distance, polarity, cfg.timing)
    candidates = list(zip(idx.tolist(), (prom / scale).tolist(), strict=True))
    return _events_from_candidates(candidates, t, cfg.n_events, selection=cfg.selection)


def detect_key_events_multi_joint(
    torques: np.ndarray, timestamps: np.ndarray | None = None,
    cfg: SegmentationConfig | None = None, joint_ids: Sequence[int] | None = None,
) -> KeyEvents:
    """Key events as extrema shared by several joints; ``torques`` is (T, J).

    ``joint_ids`` names the columns (1-based joint numbers) for the report; default 1..J.
    """
    cfg = cfg or SegmentationConfig()
    torques = np.asarray(torques, dtype=np.float64)
    if torques.ndim != 2:
        raise ValueError(f"torques must be (T, J), found shape {torques.shape}")
    joint_ids = list(joint_ids) if joint_ids is not None else list(range(1, torques.shape[1] + 1))
    t = (np.arange(len(torques)) * cfg.default_dt if timestamps is None
         else np.asarray(timestamps, dtype=np.float64))
    dt = _median_dt(t, cfg.default_dt)
    signal = _detector_signal(torques, dt, cfg)
    polarity = "max" if cfg.signal == "rate" else cfg.polarity
    distance = max(int(round(cfg.min_distance_s / dt)), 1)
    pooled = []  # (index, relative prominence, joint)
    for col, joint in enumerate(joint_ids):
        scale = _robust_range(signal[:, col])
        if scale <= 0:
            continue
        threshold = max(cfg.prominence * scale, cfg.min_prominence)
        idx, prom = find_extrema(signal[:, col], threshold, distance, polarity, cfg.timing)
        pooled += [(i, p / scale, joint) for i, p in zip(idx.tolist(), prom.tolist(), strict=True)]
    tolerance = max(int(round(cfg.sync_tolerance_s / dt)), 0)
    groups = _group_synchronized(pooled, tolerance)
    candidates, members = [], {}
    for group in groups:
        if len(group) < cfg.min_joints:
            continue
        weights = np.array([p for _, p, _ in group])
        index = int(round(float(np.average([i for i, _, _ in group], weights=weights))))
        candidates.append((index, float(weights.sum())))
        members[index] = sorted(j for _, _, j in group)
    kept = _keep_separated(candidates, distance)
    return _events_from_candidates(kept, t, cfg.n_events, [members[i] for i, _ in kept],
                                   cfg.selection)


def _group_synchronized(pooled: list[tuple[int, float, int]], tolerance: int):
    """Chain extrema whose times lie within ``tolerance`` steps; one extremum per joint.

    Walking in time order, an extremum joins the open group when it is close to the group's
    first member; if its joint is already in the group, the more prominent one stays.
    """
    groups: list[dict[int, tuple[int, float, int]]] = []
    for item in sorted(pooled):
        index, prom, joint = item
        if groups and index - min(i for i, _, _ in groups[-1].values()) <= tolerance:
            group = groups[-1]
            if joint not in group or group[joint][1] < prom:
                group[joint] = item
        else:
            groups.append({joint: item})
    return [list(g.values()) for g in groups]


def phase_labels_from_events(indices: np.ndarray, n_steps: int) -> np.ndarray:
    """Phase label per step: the number of found events at or before the step."""
    labels = np.zeros(n_steps, dtype=np.int64)
    for index in sorted(int(i) for i in indices if i >= 0):
        labels[index:] += 1
    return labels


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"segment config 'method' must be one of {METHODS}, found {method!r}")
    return method


def episode_keys(method: str) -> list[str]:
    """The episode keys a method reads (``timestamp``, and a perturbed demonstration's
    ``command_offset``, where the dataset has them)."""
    extra = (["robot_state", "action", COMMAND_OFFSET] if check_method(method) == "progress"
             else [])
    return ["joint_torque", "timestamp"] + extra


def segment_episode(
    episode: Mapping[str, np.ndarray], cfg: SegmentationConfig | None = None,
    method: str = "joint", episode_index: int = 0, progress=None,
) -> EpisodeSegmentation:
    """Segment one episode (a dict with ``joint_torque`` (T, 14), optional ``timestamp``;
    method progress also needs ``robot_state`` and ``action``, and ``progress``, the tracker's
    ProgressConfig, default its defaults)."""
    cfg = cfg or SegmentationConfig()
    check_method(method)
    if "joint_torque" not in episode:
        raise ValueError(f"episode {episode_index} has no 'joint_torque'; "
                         f"found keys {sorted(episode)}")
    torque = np.asarray(episode["joint_torque"])
    if torque.ndim != 2 or torque.shape[1] != N_ARM_JOINTS:
        raise ValueError(f"episode {episode_index} 'joint_torque' must be (T, {N_ARM_JOINTS}), "
                         f"found {torque.shape}")
    t = episode_timestamps(episode, len(torque), cfg.default_dt)
    dt = _median_dt(t, cfg.default_dt)
    if method == "joint":
        column = torque[:, joint_column(cfg.arm, cfg.joint)]
        events = detect_key_events(column, t, cfg)
        signal = smooth_signal(column, dt, cfg.smoothing, cfg.smoothing_window_s)
    elif method == "progress":
        events, signal = _progress_key_events(episode, t, cfg, progress)
    else:
        arm_torque = torque[:, arm_joint_slice(cfg.arm)]
        columns = [j - 1 for j in cfg.joints]
        events = detect_key_events_multi_joint(arm_torque[:, columns], t, cfg, cfg.joints)
        signal = smooth_signal(arm_torque[:, columns], dt, cfg.smoothing, cfg.smoothing_window_s)
    labels = phase_labels_from_events(events.indices, len(torque))
    return EpisodeSegmentation(episode_index, method, events, labels, t, signal)


def _progress_key_events(episode, t: np.ndarray, cfg: SegmentationConfig,
                         progress) -> tuple[KeyEvents, np.ndarray]:
    """The events and the poured fraction (the signal this detector sees)."""
    # imported here: the tracker brings the MuJoCo model, which the torque detectors need not
    from diffpour.force.segment_progress import progress_events

    indices, fraction = progress_events({**episode, "timestamp": t}, cfg, progress)
    times = np.where(indices >= 0, t[np.clip(indices, 0, None)], np.nan)
    return KeyEvents(EVENT_NAMES, indices, times, np.full(3, np.nan)), fraction


def segment_replay_buffer(replay_buffer, cfg: SegmentationConfig | None = None,
                          method: str = "joint", episodes: Sequence[int] | None = None,
                          progress=None):
    """Segment the chosen episodes (default all) of a ReplayBuffer; ``progress``: the
    tracker's ProgressConfig for method progress."""
    keys = [k for k in episode_keys(method) if k in replay_buffer]
    chosen = range(replay_buffer.n_episodes) if episodes is None else episodes
    return [segment_episode(replay_buffer.get_episode(i, keys=keys), cfg, method, i, progress)
            for i in chosen]


def config_dict(cfg: SegmentationConfig) -> dict:
    """JSON-ready copy of a config (for reports)."""
    out = asdict(cfg)
    out["joints"] = list(cfg.joints)
    return out
