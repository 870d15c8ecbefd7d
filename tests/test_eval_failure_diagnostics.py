"""FailureTrace: the scene at the step a rollout's first failure label fired."""

import pytest

from diffpour.env_runner.failure_diagnostics import FailureTrace, summarize


def info(mode="none", tilt=0.0, source=50, target=0, above=0.05, axis=0.02, force=0.0,
         subtasks=None):
    return {"failure_mode": mode, "container_force": force, "subtasks": subtasks or {},
            "grains": {"source": source, "target": target, "flight": 0, "spilled": 0},
            "pour_pose": {"tilt_deg": tilt, "mouth_above_rim": above,
                          "mouth_axis_distance": axis}}


def test_the_first_failure_is_kept_with_its_stage():
    carry = FailureTrace()
    carry.update(0, info(tilt=3.0))
    carry.update(1, info("container_collision", tilt=4.0, above=0.004, force=25.0))
    carry.update(2, info("spillage", tilt=90.0))  # later labels do not replace it
    record = carry.as_dict()
    assert record["step"] == 1 and record["failure_mode"] == "container_collision"
    assert record["stage"] == "before_tilt" and record["container_force"] == 25.0
    assert record["max_tilt_deg_before"] == 3.0 and record["mouth_above_rim"] == 0.004

    pour = FailureTrace()
    pour.update(0, info(tilt=80.0, source=40, target=10))
    pour.update(1, info("spillage", tilt=20.0, source=39, target=10))  # turned back, not empty
    assert pour.as_dict()["stage"] == "pouring"

    after = FailureTrace()
    after.update(0, info(tilt=120.0, source=0, target=50))
    after.update(1, info("container_collision", tilt=60.0, source=0, target=50))
    assert after.as_dict()["stage"] == "emptied"
    assert after.as_dict()["max_tilt_deg_before"] == 120.0

    clean = FailureTrace()
    clean.update(0, info(tilt=100.0))
    assert clean.as_dict() is None
    assert summarize([carry.as_dict(), pour.as_dict(), after.as_dict(), None]) == {
        "container_collision/before_tilt": 1, "container_collision/emptied": 1,
        "spillage/pouring": 1}


def test_a_timeout_says_where_the_trial_stood_and_for_how_long_it_had_not_moved():
    held = {"right_grasp": True, "left_grasp": True, "start_pouring": False}
    stall = FailureTrace()
    stall.update(0, info(above=0.30, axis=0.20))
    stall.update(1, info(above=0.20, axis=0.10, subtasks={"right_grasp": True}))
    for step in range(2, 10):  # carried over the target, then held there (drifting < 10 mm)
        stall.update(step, info(above=0.06 + 0.001 * step, axis=0.03, subtasks=held))
    stall.finish(9, info(above=0.069, axis=0.03, subtasks=held))
    record = stall.as_dict()
    assert record["failure_mode"] == "timeout" and record["stage"] == "before_tilt"
    assert record["step"] == 9 and record["still_steps"] == 8
    assert record["reached"] == {"right_grasp": 1, "left_grasp": 2}

    moving = FailureTrace()
    for step in range(10):  # still tilting at the end
        moving.update(step, info(tilt=10.0 * step, subtasks=held))
    moving.finish(9, info(tilt=90.0, subtasks=held))
    assert moving.as_dict()["still_steps"] == 1 and moving.as_dict()["stage"] == "pouring"

    failed = FailureTrace()  # a label that fired keeps its record
    failed.update(0, info("spillage"))
    failed.finish(5, info())
    assert failed.as_dict()["failure_mode"] == "spillage" and "still_steps" not in failed.as_dict()
    assert summarize([record, moving.as_dict()]) == {"timeout/before_tilt": 1,
                                                     "timeout/pouring": 1}


def test_a_policy_that_repeats_one_chunk_is_still_over_the_chunk():
    # A stalled policy replays the same 6-step chunk: up and down by 2 cm within it.
    zigzag = [0.0, 0.02, -0.005, 0.018, 0.0, 0.015]
    traces = {window: FailureTrace(window=window) for window in (1, 6)}
    for trace in traces.values():
        for step in range(60):  # carried in, 1 cm per step
            trace.update(step, info(above=0.6 - 0.01 * step, axis=0.30))
        for step in range(60, 300):
            trace.update(step, info(above=0.2 + zigzag[step % 6], axis=0.30))
        trace.finish(299, info(above=0.2 + zigzag[299 % 6], axis=0.30))
    per_step, per_chunk = traces[1].as_dict(), traces[6].as_dict()
    assert per_step["still_steps"] <= 2  # every step leaves a 10 mm band
    assert 230 <= per_chunk["still_steps"] <= 240  # still since the carry ended
    moved = per_chunk["moved_last_100_steps"]
    assert moved["mouth_above_rim"] < 0.001 and moved["tilt_deg"] == 0.0
    assert per_step["moved_last_100_steps"]["mouth_above_rim"] > 0.02
    with pytest.raises(ValueError, match="window"):
        FailureTrace(window=0)


def test_kept_poses_are_the_path_to_the_failure():
    trace = FailureTrace(keep_poses=True)
    for step in range(5):
        trace.update(step, info(tilt=10.0 * step, source=50 - step))
    trace.update(5, info("spillage", tilt=50.0, source=44))
    trace.update(6, info(tilt=60.0))  # after the record: not kept
    poses = trace.as_dict()["poses"]
    assert [row[0] for row in poses] == [0, 1, 2, 3, 4, 5]
    assert poses[5] == [5, 50.0, 0.05, 0.02, 44]
    plain = FailureTrace()
    plain.update(0, info("spillage"))
    assert "poses" not in plain.as_dict()
