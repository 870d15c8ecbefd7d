"""Why a rollout did or did not grasp: where each hand was when its gripper first closed.

A policy that never reaches ``right_grasp`` may close the gripper too early or never, close
it off the container's axis, or push the container away on the approach. ``GraspTrace``
follows one trial's ``info["approach"]`` and gripper commands and keeps, per arm, the step
of the first close command, the hand's distance to the container's axis and height there,
the closest the open hand came to the axis, and how far the container was pushed before the
close; ``summarize`` reduces the traces of many trials to medians and counts.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from diffpour.common.schema import ARMS

# info["approach"] arms -> their gripper command, robot_state[schema.GRIPPERS][i]
ARM_GRIPPER_INDEX = {arm: i for i, arm in enumerate(ARMS)}
CLOSED = 0.5


class GraspTrace:
    def __init__(self):
        self.per_arm = {
            arm: {"close_step": None, "axis_distance_at_close": None, "height_at_close": None,
                  "min_open_axis_distance": float("inf"), "shift_at_close": None,
                  "max_shift": 0.0}
            for arm in ARM_GRIPPER_INDEX
        }

    def update(self, step: int, gripper_cmd: np.ndarray, info: Mapping) -> None:
        approach = info.get("approach")
        if approach is None:
            return
        for arm, i in ARM_GRIPPER_INDEX.items():
            rec, now = self.per_arm[arm], approach[arm]
            if rec["close_step"] is not None:
                continue
            rec["max_shift"] = max(rec["max_shift"], now["shift"])
            if gripper_cmd[i] > CLOSED:
                rec.update(close_step=step, axis_distance_at_close=now["axis_distance"],
                           height_at_close=now["height"], shift_at_close=now["shift"])
            else:
                rec["min_open_axis_distance"] = min(rec["min_open_axis_distance"],
                                                    now["axis_distance"])

    def as_dict(self) -> dict:
        out = {}
        for arm, rec in self.per_arm.items():
            rec = dict(rec)
            if not np.isfinite(rec["min_open_axis_distance"]):
                rec["min_open_axis_distance"] = None
            out[arm] = rec
        return out


def summarize(traces: Iterable[Mapping]) -> dict:
    """Per arm: trials whose gripper closed, and medians of the figures at the close."""
    traces = list(traces)
    out = {}
    for arm in ARM_GRIPPER_INDEX:
        recs = [t[arm] for t in traces if t]
        closed = [r for r in recs if r["close_step"] is not None]

        def median(key, rows):
            values = [r[key] for r in rows if r[key] is not None]
            return float(np.median(values)) if values else None

        out[arm] = {
            "trials": len(recs),
            "closed": len(closed),
            "median_close_step": median("close_step", closed),
            "median_axis_distance_at_close": median("axis_distance_at_close", closed),
            "median_height_at_close": median("height_at_close", closed),
            "median_min_open_axis_distance": median("min_open_axis_distance", recs),
            "median_shift_before_close": median("max_shift", recs),
        }
    return out
