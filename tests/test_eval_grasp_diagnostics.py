"""The grasp trace keeps where each hand was when its gripper first closed."""

import numpy as np

from diffpour.env_runner.grasp_diagnostics import GraspTrace, summarize


def _info(right_distance, right_shift, left_distance=0.2):
    return {"approach": {
        "right": {"axis_distance": right_distance, "height": 0.04, "shift": right_shift},
        "left": {"axis_distance": left_distance, "height": 0.05, "shift": 0.0},
    }}


def test_the_first_close_is_kept_and_later_steps_do_not_change_it():
    trace = GraspTrace()
    open_, right_closed = np.array([0.0, 0.0]), np.array([0.0, 1.0])
    trace.update(0, open_, _info(0.30, 0.0))
    trace.update(1, open_, _info(0.02, 0.004))
    trace.update(2, right_closed, _info(0.015, 0.006))
    trace.update(3, right_closed, _info(0.0, 0.05))  # after the close: ignored
    right = trace.as_dict()["right"]
    assert right["close_step"] == 2
    assert right["axis_distance_at_close"] == 0.015
    assert right["min_open_axis_distance"] == 0.02
    assert right["shift_at_close"] == 0.006 and right["max_shift"] == 0.006
    left = trace.as_dict()["left"]
    assert left["close_step"] is None and left["min_open_axis_distance"] == 0.2


def test_summary_counts_closed_grippers_and_takes_medians():
    traces = []
    for distance in (0.01, 0.03, 0.05):
        trace = GraspTrace()
        trace.update(0, np.array([0.0, 1.0]), _info(distance, 0.0))
        traces.append(trace.as_dict())
    never = GraspTrace()
    never.update(0, np.zeros(2), _info(0.4, 0.1))
    traces.append(never.as_dict())
    summary = summarize(traces)
    assert summary["right"]["trials"] == 4 and summary["right"]["closed"] == 3
    assert summary["right"]["median_axis_distance_at_close"] == 0.03
    assert summary["left"]["closed"] == 0 and summary["left"]["median_close_step"] is None
