"""Where a rollout failed: the scene at the step its failure label fired.

A failure mode alone does not say which part of the task went wrong: ``container_collision``
may be the upright source landing on the target's rim during the carry, the tilted source
pressed onto it mid-pour, or the emptied source struck on its way back. ``FailureTrace``
follows one trial's ``info`` and keeps, at the first step with a failure label, the source's
tilt and the largest tilt before it, where its mouth was relative to the target's rim, the
containers' contact force and the grain counts; ``stage`` names the part of the task:
``before_tilt`` (the source never tilted past 30°), ``pouring`` (tilted, grains still in
it) or ``emptied`` (the source was empty). ``summarize`` counts (failure mode, stage) pairs
over trials.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping

TILTED_DEG = 30.0


class FailureTrace:
    def __init__(self):
        self.max_tilt_deg = 0.0
        self.record: dict | None = None

    def update(self, step: int, info: Mapping) -> None:
        if self.record is not None or "pour_pose" not in info:
            return
        pose = info["pour_pose"]
        if info.get("failure_mode", "none") == "none":
            self.max_tilt_deg = max(self.max_tilt_deg, pose["tilt_deg"])
            return
        grains = dict(info["grains"])
        tilted = max(self.max_tilt_deg, pose["tilt_deg"]) >= TILTED_DEG
        if grains["source"] == 0 and grains["target"] > 0:
            stage = "emptied"
        else:
            stage = "pouring" if tilted else "before_tilt"
        self.record = {
            "step": step,
            "failure_mode": info["failure_mode"],
            "stage": stage,
            "tilt_deg": pose["tilt_deg"],
            "max_tilt_deg_before": self.max_tilt_deg,
            "mouth_above_rim": pose["mouth_above_rim"],
            "mouth_axis_distance": pose["mouth_axis_distance"],
            "container_force": float(info.get("container_force", 0.0)),
            "grains": grains,
        }

    def as_dict(self) -> dict | None:
        return None if self.record is None else dict(self.record)


def summarize(traces: Iterable[Mapping | None]) -> dict[str, int]:
    """Counts of "failure_mode/stage" over the traces of failed trials."""
    return dict(sorted(Counter(f"{t['failure_mode']}/{t['stage']}"
                               for t in traces if t is not None).items()))
