"""Subtask detectors (thesis section 5.6) and failure labels, computed from the sim state.

Subtasks, in task order: ``right_grasp`` (the empty target is held by the right gripper),
``left_grasp`` (the filled source is held by the left gripper), ``start_pouring`` (a stable
tilted pose with the source's mouth above the target), ``success`` (every grain in the target,
none spilled, both arms back at home, no failure before). Each flag latches once reached.

Failure labels: ``grasp_failure`` (a held container was lost, or a gripper closed on
nothing), ``stagnation`` (neither arm moved and no grain reached the target for a set time),
``spillage`` (grains ended outside both containers), ``container_collision`` (the contact
force between the two containers exceeded a threshold). The first label that fires is the
episode's ``failure_mode``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from diffpour.common.schema import ARMS
from diffpour.sim.grains import GrainCounts

SUBTASKS = ("right_grasp", "left_grasp", "start_pouring", "success")
FAILURES = ("grasp_failure", "stagnation", "spillage", "container_collision")


@dataclass
class SceneState:
    """What the detectors need from one instant of the simulation."""

    time: float
    grains: GrainCounts
    n_grains: int
    right_holds_target: bool
    left_holds_source: bool
    gripper_cmd: np.ndarray  # (N_GRIPPERS,) in ARMS order, in [0, 1]
    finger_travel: np.ndarray  # (N_GRIPPERS,) in ARMS order [m]; 0 open
    source_tilt: float  # angle between the source axis and world z [rad]
    source_tilt_rate: float  # [rad/s]
    source_mouth: np.ndarray  # (3,) world
    target_mouth: np.ndarray  # (3,) world
    target_radius: float
    container_force: float  # normal force between source and target [N]
    arm_q: np.ndarray  # (N_ARM_JOINTS,) as in robot_state (common/schema.py)
    home_q: np.ndarray  # (N_ARM_JOINTS,)
    # Both fingers touch the container (held or being set down on the table).
    right_grips_target: bool = False
    left_grips_source: bool = False


@dataclass
class SubtaskThresholds:
    pour_min_tilt_deg: float = 60.0
    pour_max_tilt_rate: float = 0.8
    pour_mouth_margin: float = 0.03
    pour_stable_time: float = 0.5
    filled_fraction: float = 0.5
    home_tolerance: float = 0.08
    success_fraction: float = 1.0
    stagnation_time: float = 10.0
    stagnation_motion: float = 0.01
    spill_threshold: int = 1
    collision_force: float = 10.0
    closed_on_nothing_travel: float = 0.0235
    closed_on_nothing_time: float = 1.0
    grasp_lost_time: float = 0.5


@dataclass
class SubtaskTracker:
    """Feeds on SceneState snapshots; latches subtask flags and failure labels."""

    thresholds: SubtaskThresholds = field(default_factory=SubtaskThresholds)

    def __post_init__(self):
        self.reset()

    def reset(self) -> None:
        self.subtasks = dict.fromkeys(SUBTASKS, False)
        self.failures = dict.fromkeys(FAILURES, False)
        self.failure_mode = "none"
        self._held = {"right": False, "left": False}
        self._pour_since: float | None = None
        self._closed_since = [None, None]
        self._lost_since = {"right": None, "left": None}
        self._motion_ref_q: np.ndarray | None = None
        self._motion_ref_time = 0.0
        self._motion_ref_target = 0

    # -- individual detectors -------------------------------------------------------------
    def _mouth_over_target(self, s: SceneState) -> bool:
        horizontal = np.linalg.norm(s.source_mouth[:2] - s.target_mouth[:2])
        return bool(
            horizontal < s.target_radius + self.thresholds.pour_mouth_margin
            and s.source_mouth[2] > s.target_mouth[2]
        )

    def _update_subtasks(self, s: SceneState) -> None:
        th = self.thresholds
        if s.right_holds_target and s.grains.target == 0:
            self.subtasks["right_grasp"] = True
        filled = s.grains.source >= th.filled_fraction * s.n_grains
        if s.left_holds_source and filled:
            self.subtasks["left_grasp"] = True
        tilted = s.source_tilt > np.radians(th.pour_min_tilt_deg)
        steady = abs(s.source_tilt_rate) < th.pour_max_tilt_rate
        if s.left_holds_source and tilted and steady and self._mouth_over_target(s):
            if self._pour_since is None:
                self._pour_since = s.time
            if s.time - self._pour_since >= th.pour_stable_time:
                self.subtasks["start_pouring"] = True
        else:
            self._pour_since = None
        all_in = s.grains.target >= th.success_fraction * s.n_grains
        at_home = np.max(np.abs(s.arm_q - s.home_q)) < th.home_tolerance
        # A failure earlier in the episode (a collision, a drop) rules success out, also where
        # the episode runs on past it, as a collection episode does.
        if all_in and s.grains.spilled == 0 and at_home and not self.failed:
            self.subtasks["success"] = True

    def _update_grasp_failure(self, s: SceneState) -> bool:
        th = self.thresholds
        failed = False
        holds = {"left": s.left_holds_source, "right": s.right_holds_target}
        grips = {"left": s.left_grips_source, "right": s.right_grips_target}
        for i, arm in enumerate(ARMS):
            closed = s.gripper_cmd[i] > 0.5
            if holds[arm]:
                self._held[arm] = True
                self._lost_since[arm] = None
            elif grips[arm]:  # set down on the table, still in the fingers: not lost
                self._lost_since[arm] = None
            elif self._held[arm] and closed:
                # Dropped while the gripper is still closed (a brief contact flicker is not).
                if self._lost_since[arm] is None:
                    self._lost_since[arm] = s.time
                if s.time - self._lost_since[arm] >= th.grasp_lost_time:
                    failed = True
            if not closed:
                self._held[arm] = False
                self._lost_since[arm] = None
            if closed and s.finger_travel[i] > th.closed_on_nothing_travel:
                if self._closed_since[i] is None:
                    self._closed_since[i] = s.time
                if s.time - self._closed_since[i] >= th.closed_on_nothing_time:
                    failed = True
            else:
                self._closed_since[i] = None
        return failed

    def _update_stagnation(self, s: SceneState) -> bool:
        th = self.thresholds
        moved = (
            self._motion_ref_q is None
            or np.max(np.abs(s.arm_q - self._motion_ref_q)) > th.stagnation_motion
        )
        poured = s.grains.target > self._motion_ref_target
        if moved or poured or self.subtasks["success"]:
            self._motion_ref_q = s.arm_q.copy()
            self._motion_ref_time = s.time
            self._motion_ref_target = s.grains.target
            return False
        return s.time - self._motion_ref_time >= th.stagnation_time

    def update(self, s: SceneState) -> None:
        self._update_subtasks(s)
        fired = {
            "grasp_failure": self._update_grasp_failure(s),
            "stagnation": self._update_stagnation(s),
            "spillage": s.grains.spilled >= self.thresholds.spill_threshold,
            "container_collision": s.container_force > self.thresholds.collision_force,
        }
        for name in FAILURES:
            if fired[name] and not self.failures[name]:
                self.failures[name] = True
                if self.failure_mode == "none":
                    self.failure_mode = name

    @property
    def failed(self) -> bool:
        return self.failure_mode != "none"
