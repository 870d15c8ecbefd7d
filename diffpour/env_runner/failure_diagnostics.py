"""Where a rollout failed: the scene at the step its failure label fired.

A failure mode alone does not say which part of the task went wrong: ``container_collision``
may be the upright source landing on the target's rim during the carry, the tilted source
pressed onto it mid-pour, or the emptied source struck on its way back. ``FailureTrace``
follows one trial's ``info`` and keeps, at the first step with a failure label, the source's
tilt and the largest tilt before it, where its mouth was relative to the target's rim, the
containers' contact force and the grain counts; ``stage`` names the part of the task:
``before_tilt`` (the source never tilted past 30°), ``pouring`` (tilted, grains still in
it) or ``emptied`` (the source was empty). A trial that ran out of steps with no label
(``timeout``) gets the same record from its last step, with ``still_steps``: for how many
steps at its end the source's mouth and tilt had stayed within 10 mm and 3° of where that
stretch began (a policy that stalls, against one still under way), the pose averaged over
each ``window`` steps (the runner's ``n_action_steps``: a stalled policy may repeat one chunk
that moves the source by centimetres and back every chunk), and ``moved_last_100_steps``:
how far that averaged pose went over the last 100 steps (the largest change of each value:
a policy that creeps a centimetre a second leaves the band soon, yet has all but stopped).
Every record also has ``reached``: the step at which each subtask was first reached, and,
with ``keep_poses``, ``poses``: [step, tilt, mouth height, mouth distance, grains in the
source] of every step up to the record's (a trial's path to its failure, for plots).
``summarize`` counts (failure mode, stage) pairs over trials.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterable, Mapping

TILTED_DEG = 30.0
STILL_M, STILL_DEG = 0.010, 3.0  # the source's mouth "still": within these of a reference
LAST_STEPS = 100  # 10 s at the simulator's 10 Hz
POSE_KEYS = ("tilt_deg", "mouth_above_rim", "mouth_axis_distance")  # info["pour_pose"]


class FailureTrace:
    def __init__(self, window: int = 1, keep_poses: bool = False):
        if window < 1:
            raise ValueError(f"FailureTrace: window must be >= 1 step, found {window}")
        self.poses: list[list[float]] | None = [] if keep_poses else None
        self.max_tilt_deg = 0.0
        self.record: dict | None = None
        self.reached: dict[str, int] = {}
        self._recent: deque[Mapping] = deque(maxlen=window)  # the poses averaged
        self._still_pose: Mapping | None = None  # where the current still stretch began
        self._still_since = 0
        self._means: deque[Mapping] = deque(maxlen=LAST_STEPS)  # the averaged poses

    def update(self, step: int, info: Mapping) -> None:
        if self.record is not None or "pour_pose" not in info:
            return
        pose = info["pour_pose"]
        if self.poses is not None:
            self.poses.append([step, *(pose[key] for key in POSE_KEYS),
                               info["grains"]["source"]])
        for name, done in info.get("subtasks", {}).items():
            if done:
                self.reached.setdefault(name, step)
        if info.get("failure_mode", "none") == "none":
            self.max_tilt_deg = max(self.max_tilt_deg, pose["tilt_deg"])
            self._recent.append(pose)
            mean = {key: sum(p[key] for p in self._recent) / len(self._recent)
                    for key in POSE_KEYS}
            self._means.append(mean)
            if self._still_pose is None or not _near(mean, self._still_pose):
                self._still_pose, self._still_since = mean, step
            return
        self.record = self._record(step, info, info["failure_mode"])

    def finish(self, step: int, info: Mapping) -> None:
        """A trial whose last step, ``step`` (``info``), came without a failure label and
        without success."""
        if self.record is None and "pour_pose" in info:
            self.record = self._record(step, info, "timeout")
            self.record["still_steps"] = step - self._still_since + 1
            self.record["moved_last_100_steps"] = {
                key: max(m[key] for m in self._means) - min(m[key] for m in self._means)
                for key in POSE_KEYS
            } if self._means else None

    def _record(self, step: int, info: Mapping, failure_mode: str) -> dict:
        pose = info["pour_pose"]
        grains = dict(info["grains"])
        tilted = max(self.max_tilt_deg, pose["tilt_deg"]) >= TILTED_DEG
        if grains["source"] == 0 and grains["target"] > 0:
            stage = "emptied"
        else:
            stage = "pouring" if tilted else "before_tilt"
        return {
            "step": step,
            "failure_mode": failure_mode,
            "stage": stage,
            "tilt_deg": pose["tilt_deg"],
            "max_tilt_deg_before": self.max_tilt_deg,
            "mouth_above_rim": pose["mouth_above_rim"],
            "mouth_axis_distance": pose["mouth_axis_distance"],
            "container_force": float(info.get("container_force", 0.0)),
            "grains": grains,
            "reached": dict(self.reached),
        }

    def as_dict(self) -> dict | None:
        if self.record is None:
            return None
        if self.poses is None:
            return dict(self.record)
        return {**self.record, "poses": list(self.poses)}


def _near(pose: Mapping, reference: Mapping) -> bool:
    return (abs(pose["tilt_deg"] - reference["tilt_deg"]) <= STILL_DEG
            and abs(pose["mouth_above_rim"] - reference["mouth_above_rim"]) <= STILL_M
            and abs(pose["mouth_axis_distance"] - reference["mouth_axis_distance"]) <= STILL_M)


def summarize(traces: Iterable[Mapping | None]) -> dict[str, int]:
    """Counts of "failure_mode/stage" over the traces of failed trials."""
    return dict(sorted(Counter(f"{t['failure_mode']}/{t['stage']}"
                               for t in traces if t is not None).items()))
