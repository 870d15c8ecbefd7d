"""Every subtask detector and failure label fires on a constructed case (and not without it).

Subtask cases are SceneState snapshots fed to the tracker; the failure labels are also
produced in the real simulator: grains knocked onto the table, a container dropped on the
other, a gripper closed on nothing, arms left idle.
"""

import numpy as np
import pytest

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.grains import GrainCounts
from diffpour.sim.pouring_env import PouringEnv
from diffpour.sim.subtasks import SceneState, SubtaskThresholds, SubtaskTracker

HOME = np.zeros(14)


def state(t=0.0, source=50, target=0, flight=0, spilled=0, **kw):
    base = dict(
        time=t,
        grains=GrainCounts(source, target, flight, spilled),
        n_grains=source + target + flight + spilled,
        right_holds_target=False,
        left_holds_source=False,
        gripper_cmd=np.zeros(2),
        finger_travel=np.zeros(2),
        source_tilt=0.0,
        source_tilt_rate=0.0,
        source_mouth=np.array([0.6, 0.2, 0.1]),
        target_mouth=np.array([0.6, -0.1, 0.2]),
        target_radius=0.0425,
        container_force=0.0,
        arm_q=HOME + 0.5,
        home_q=HOME,
    )
    base.update(kw)
    return SceneState(**base)


def test_right_grasp_needs_the_empty_target_held():
    tracker = SubtaskTracker()
    tracker.update(state(right_holds_target=False))
    assert not tracker.subtasks["right_grasp"]
    tracker.update(state(right_holds_target=True, gripper_cmd=np.array([0, 1.0])))
    assert tracker.subtasks["right_grasp"]


def test_left_grasp_needs_the_filled_source_held():
    tracker = SubtaskTracker()
    tracker.update(state(source=10, spilled=40, left_holds_source=True))  # mostly empty
    assert not tracker.subtasks["left_grasp"]
    tracker.update(state(source=50, left_holds_source=True))
    assert tracker.subtasks["left_grasp"]


def test_start_pouring_needs_a_stable_tilt_over_the_target():
    tracker = SubtaskTracker()
    over = dict(left_holds_source=True, source_tilt=np.radians(100),
                source_mouth=np.array([0.6, -0.09, 0.25]))
    tracker.update(state(t=0.0, source_tilt_rate=2.0, **over))  # still swinging
    tracker.update(state(t=0.6, source_tilt_rate=2.0, **over))
    assert not tracker.subtasks["start_pouring"]
    away = {**over, "source_mouth": np.array([0.6, 0.2, 0.25])}
    tracker.update(state(t=1.0, **away))
    tracker.update(state(t=1.6, **away))
    assert not tracker.subtasks["start_pouring"]
    tracker.update(state(t=2.0, **over))
    tracker.update(state(t=2.3, **over))
    assert not tracker.subtasks["start_pouring"]  # not yet held for 0.5 s
    tracker.update(state(t=2.6, **over))
    assert tracker.subtasks["start_pouring"]


def test_success_needs_all_grains_in_target_and_arms_home():
    tracker = SubtaskTracker()
    tracker.update(state(source=0, target=49, spilled=1, arm_q=HOME))
    assert not tracker.subtasks["success"]
    tracker.update(state(source=0, target=50, arm_q=HOME + 0.3))
    assert not tracker.subtasks["success"]
    tracker.update(state(source=0, target=50, arm_q=HOME + 0.01))
    assert not tracker.subtasks["success"]  # the first snapshot had a spilled grain
    assert tracker.failure_mode == "spillage"
    clean = SubtaskTracker()
    clean.update(state(source=0, target=50, arm_q=HOME + 0.3))
    clean.update(state(source=0, target=50, arm_q=HOME + 0.01))
    assert clean.subtasks["success"] and clean.failure_mode == "none"


def test_a_collision_before_the_end_rules_success_out():
    # A collection episode runs on past a failure: pressing the containers together on the
    # way must not come out as a successful demonstration.
    tracker = SubtaskTracker()
    tracker.update(state(t=0.0, source=20, target=30, container_force=40.0))
    tracker.update(state(t=5.0, source=0, target=50, arm_q=HOME))
    assert tracker.failure_mode == "container_collision"
    assert not tracker.subtasks["success"]


def test_failure_labels_on_snapshots():
    tracker = SubtaskTracker(SubtaskThresholds(stagnation_time=2.0))
    closed = np.array([0.0, 1.0])
    tracker.update(state(t=0.0, right_holds_target=True, gripper_cmd=closed))
    tracker.update(state(t=0.3, gripper_cmd=closed))  # brief contact loss: tolerated
    assert not tracker.failures["grasp_failure"]
    tracker.update(state(t=0.9, gripper_cmd=closed))
    assert tracker.failures["grasp_failure"]
    assert tracker.failure_mode == "grasp_failure"
    tracker.update(state(t=1.0, gripper_cmd=closed, container_force=25.0))
    assert tracker.failures["container_collision"]
    assert not tracker.failures["stagnation"]
    tracker.update(state(t=3.1, gripper_cmd=closed))
    assert tracker.failures["stagnation"]
    assert tracker.failure_mode == "grasp_failure"  # the first label stays the mode


def test_setting_a_held_container_down_is_not_a_lost_grasp():
    """On the table but still in both fingers (the expert sets the filled target down
    before letting go): no grasp failure however long the gripper stays closed."""
    tracker = SubtaskTracker()
    closed = np.array([0.0, 1.0])
    tracker.update(state(t=0.0, right_holds_target=True, right_grips_target=True,
                         gripper_cmd=closed))
    tracker.update(state(t=2.0, right_grips_target=True, gripper_cmd=closed))
    assert not tracker.failures["grasp_failure"]
    tracker.update(state(t=2.2, gripper_cmd=closed))  # out of the fingers: lost
    tracker.update(state(t=2.8, gripper_cmd=closed))
    assert tracker.failures["grasp_failure"]


def test_pouring_progress_is_not_stagnation():
    tracker = SubtaskTracker(SubtaskThresholds(stagnation_time=1.0))
    for k in range(30):  # arms still, but grains keep arriving in the target
        tracker.update(state(t=0.1 * k, source=50 - k, target=k))
    assert not tracker.failures["stagnation"]


@pytest.fixture(scope="module")
def env():
    env = PouringEnv(cameras=(), n_grains=(20, 20), torque_noise_std=0.0,
                     thresholds=SubtaskThresholds(stagnation_time=1.0))
    yield env
    env.close()


def hold(env, grip=(0.0, 0.0)):
    return np.concatenate([env.home_q, grip])


def run(env, seconds, grip=(0.0, 0.0)):
    info = env.info()
    for _ in range(round(seconds / env.control_dt)):
        _, _, _, _, info = env.step(hold(env, grip))
    return info


def test_env_spillage(env):
    env.reset(seed=0)
    assert run(env, 0.3)["failures"]["spillage"] is False
    adr = env.grain_qpos[0]
    env.data.qpos[adr : adr + 3] = [0.5, 0.0, 0.01]
    info = run(env, 0.3)
    assert info["failures"]["spillage"] and info["grains"]["spilled"] == 1


def test_env_container_collision(env):
    env.reset(seed=0)
    tgt = env.obj_qpos["target"]
    src = env.obj_qpos["source"]
    # Drop the source onto the rim of the target.
    env.data.qpos[src : src + 3] = env.data.qpos[tgt : tgt + 3] + [0.04, 0.0, 0.12]
    env.data.qvel[env.obj_dof["source"] + 2] = -1.5
    info = run(env, 0.5)
    assert info["failures"]["container_collision"]


def test_env_grasp_failure_when_closing_on_nothing(env):
    env.reset(seed=0)
    assert not run(env, 0.5, grip=(0.0, 1.0))["failures"]["grasp_failure"]
    info = run(env, 1.5, grip=(0.0, 1.0))
    assert info["failures"]["grasp_failure"]


def test_env_stagnation_when_idle(env):
    env.reset(seed=0)
    info = run(env, 1.5)
    assert info["failures"]["stagnation"] and info["failure_mode"] == "stagnation"
