"""Safety filter of the targets a policy commands to the two iiwa 7 arms.

An action is 16-d: left q1..q7, right q1..q7 [rad], left gripper, right gripper [0 open..1
closed], one per control period. Each target passes these checks before it reaches an arm,
against the last target that passed (the arms' pose at :meth:`ActionSafetyFilter.reset`):

  non_finite    a NaN or Inf anywhere: always stops, in every mode, even when disabled
  joint_limit   every joint inside the range of the iiwa 7 model (sim/assets/iiwa7.xml)
                less ``joint_margin_rad``
  joint_step    each arm's step at most ``max_joint_speed_fraction`` of the data-sheet joint
                speeds (pouring_env.JOINT_SPEED_LIMITS) times the control period
  gripper_rate  each gripper command changes at most ``max_gripper_rate`` per second
  workspace     optional: each arm's TCP (forward kinematics of the iiwa 7 model) inside
                a box in that arm's base frame

``mode=clamp`` sends the nearest target that passes: a joint at its limit, the arm's step
shortened as a whole (its direction in joint space kept), the gripper at its rate, the arm as
far along its step as stays inside the box. ``mode=stop`` holds the last safe target for the
rest of the chunk. Every intervention is counted (:meth:`ActionSafetyFilter.report`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import mujoco
import numpy as np

from diffpour.common.config import to_plain
from diffpour.common.schema import ACTION_DIM, ARMS, GRIPPERS, JOINTS_PER_ARM, arm_joint_slice
from diffpour.force.gravity import default_model
from diffpour.sim.pouring_env import JOINT_SPEED_LIMITS
from diffpour.sim.scene import SCENE_XML

MODES = ("clamp", "stop")
CHECKS = ("non_finite", "joint_limit", "joint_step", "gripper_rate", "workspace")
BISECTION_STEPS = 20  # 2^-20 of one step: far below a micrometre at the TCP


@dataclass(frozen=True)
class ActionSafetyConfig:
    """Settings of :class:`ActionSafetyFilter` (the node conf/safety/iiwa7.yaml)."""

    enabled: bool = True
    mode: str = "clamp"
    control_hz: float = 10.0
    joint_margin_rad: float = 0.01
    max_joint_speed_fraction: float = 0.8
    max_gripper_rate: float = 2.0
    # {arm: {"min": [x, y, z], "max": [x, y, z]}} in metres, the arm's base frame; None: off.
    workspace: Mapping[str, Mapping[str, Sequence[float]]] | None = None

    def __post_init__(self) -> None:
        def fail(message: str) -> ValueError:
            return ValueError(f"action safety config: {message}")

        if self.mode not in MODES:
            raise fail(f"mode must be one of {MODES}, found {self.mode!r}")
        if not self.control_hz > 0:
            raise fail(f"control_hz must be > 0, found {self.control_hz!r}")
        if not 0 <= self.joint_margin_rad < 0.5:
            raise fail(f"joint_margin_rad must be in [0, 0.5), found {self.joint_margin_rad!r}")
        if not 0 < self.max_joint_speed_fraction <= 1:
            raise fail("max_joint_speed_fraction (of the data-sheet speeds) must be in (0, 1], "
                       f"found {self.max_joint_speed_fraction!r}")
        if not self.max_gripper_rate > 0:
            raise fail(f"max_gripper_rate must be > 0, found {self.max_gripper_rate!r}")
        for arm, box in (self.workspace or {}).items():
            if arm not in ARMS:
                raise fail(f"workspace arm must be one of {ARMS}, found {arm!r}")
            if not isinstance(box, Mapping) or set(box) != {"min", "max"}:
                raise fail(f"workspace.{arm} must have exactly 'min' and 'max', found {box!r}")
            low, high = (np.asarray(box[k], dtype=float) for k in ("min", "max"))
            if low.shape != (3,) or high.shape != (3,) or not (low < high).all():
                raise fail(f"workspace.{arm}: min and max must be [x, y, z] with min < max, "
                           f"found min={box['min']!r} max={box['max']!r}")

    @classmethod
    def from_config(cls, cfg: ActionSafetyConfig | Mapping | None) -> ActionSafetyConfig:
        """The config from a mapping (a Hydra node); missing keys take the defaults."""
        if cfg is None:
            return cls()
        if isinstance(cfg, cls):
            return cfg
        values = to_plain(cfg)
        if not isinstance(values, Mapping):
            raise ValueError(f"action safety config must be a mapping, found {values!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"action safety config: unknown key(s) {unknown}; "
                             f"known: {sorted(known)}")
        return cls(**values)


@dataclass(frozen=True)
class SafeStep:
    """One filtered target: what to send, which checks changed it, whether it holds."""

    target: np.ndarray
    reasons: tuple[str, ...]
    stopped: bool


@functools.cache
def _scene_model() -> mujoco.MjModel:
    """The workcell with both arms (no containers or grains): kinematics only."""
    return mujoco.MjModel.from_xml_path(str(SCENE_XML))


def joint_ranges() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 14 arm joints in action order, from the iiwa 7 model."""
    model = _scene_model()
    ids = [model.joint(f"{arm}/A{i}").id for arm in ARMS for i in range(1, JOINTS_PER_ARM + 1)]
    return model.jnt_range[ids, 0].copy(), model.jnt_range[ids, 1].copy()


class TcpBox:
    """A box for one arm's TCP in the arm's own base frame (forward kinematics of the
    project's iiwa 7 model, the same as the ee_pose observation's)."""

    def __init__(self, arm: str, low: Sequence[float], high: Sequence[float]):
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)
        self.arm_model = default_model().arms[arm]

    def tcp(self, q: np.ndarray) -> np.ndarray:
        pos, _ = self.arm_model.tcp_pose(q)
        return pos

    def contains(self, q: np.ndarray) -> bool:
        p = self.tcp(q)
        return bool(((p >= self.low) & (p <= self.high)).all())


class ActionSafetyFilter:
    """Filters one target per control period against the last safe one (module docstring)."""

    def __init__(self, config: ActionSafetyConfig | Mapping | None = None):
        self.config = ActionSafetyConfig.from_config(config)
        cfg = self.config
        lower, upper = joint_ranges()
        self.lower = lower + cfg.joint_margin_rad
        self.upper = upper - cfg.joint_margin_rad
        period = 1.0 / cfg.control_hz
        self.max_joint_step = np.tile(JOINT_SPEED_LIMITS, len(ARMS)) * (
            cfg.max_joint_speed_fraction * period
        )
        self.max_gripper_step = cfg.max_gripper_rate * period
        self.boxes = {
            arm: TcpBox(arm, box["min"], box["max"]) for arm, box in (cfg.workspace or {}).items()
        }
        self._last: np.ndarray | None = None
        self.counts = dict.fromkeys(CHECKS, 0)
        self.steps = 0
        self.intervened_steps = 0
        self.held_steps = 0

    # ------------------------------------------------------------------ state
    def reset(self, robot_state: Any) -> None:
        """Start from the arms' current targets (robot_state: joints + gripper commands)."""
        state = np.asarray(robot_state, dtype=np.float64)
        if state.shape != (ACTION_DIM,) or not np.isfinite(state).all():
            raise ValueError(f"ActionSafetyFilter.reset: robot_state must be {ACTION_DIM} finite "
                             f"values, found shape {state.shape}: {state.tolist()}")
        self._last = state.copy()

    @property
    def last_target(self) -> np.ndarray:
        """The last target that passed (what holding position sends)."""
        if self._last is None:
            raise RuntimeError("ActionSafetyFilter: call reset(robot_state) before filtering, "
                               "so the step limits know where the arms are")
        return self._last.copy()

    # ------------------------------------------------------------------ filtering
    def step(self, action: Any) -> SafeStep:
        """Filter the target of one control period."""
        last = self.last_target
        target = np.array(action, dtype=np.float64)
        if target.shape != (ACTION_DIM,):
            raise ValueError(f"ActionSafetyFilter.step: action must have shape ({ACTION_DIM},), "
                             f"found {target.shape}")
        self.steps += 1
        if not np.isfinite(target).all():
            return self._hold(("non_finite",))
        if not self.config.enabled:
            self._last = target
            return SafeStep(target.copy(), (), False)
        reasons = [name for name, check in (
            ("joint_limit", self._limit_joints),
            ("joint_step", self._limit_joint_steps),
            ("gripper_rate", self._limit_grippers),
            ("workspace", self._limit_workspace),
        ) if check(target, last)]
        if reasons and self.config.mode == "stop":
            return self._hold(tuple(reasons))
        if reasons:
            self._count(reasons)
        self._last = target
        return SafeStep(target.copy(), tuple(reasons), False)

    def filter_chunk(self, actions: Any) -> np.ndarray:
        """Filter a chunk in execution order; after a stop the rest of it holds."""
        out = []
        for action in actions:
            result = self.step(action)
            out.append(result.target)
            if result.stopped:
                break
        rest = len(actions) - len(out)
        self.steps += rest
        self.held_steps += rest
        out += [self._last.copy()] * rest
        return np.stack(out) if out else np.zeros((0, ACTION_DIM))

    def _hold(self, reasons: tuple[str, ...]) -> SafeStep:
        self._count(reasons)
        self.held_steps += 1
        return SafeStep(self._last.copy(), reasons, True)

    def _count(self, reasons) -> None:
        self.intervened_steps += 1
        for reason in reasons:
            self.counts[reason] += 1

    # Each check clamps ``target`` in place and says whether it changed anything.
    def _limit_joints(self, target: np.ndarray, last: np.ndarray) -> bool:
        joints = target[: len(self.lower)]
        outside = (joints < self.lower) | (joints > self.upper)
        joints[:] = np.clip(joints, self.lower, self.upper)
        return bool(outside.any())

    def _limit_joint_steps(self, target: np.ndarray, last: np.ndarray) -> bool:
        changed = False
        for arm in ARMS:
            joints = arm_joint_slice(arm)
            delta = target[joints] - last[joints]
            ratio = np.max(np.abs(delta) / self.max_joint_step[joints])
            if ratio > 1.0:
                target[joints] = last[joints] + delta / ratio
                changed = True
        return changed

    def _limit_grippers(self, target: np.ndarray, last: np.ndarray) -> bool:
        delta = target[GRIPPERS] - last[GRIPPERS]
        over = np.abs(delta) > self.max_gripper_step
        step = self.max_gripper_step
        target[GRIPPERS] = last[GRIPPERS] + np.clip(delta, -step, step)
        return bool(over.any())

    def _limit_workspace(self, target: np.ndarray, last: np.ndarray) -> bool:
        changed = False
        for arm, box in self.boxes.items():
            joints = arm_joint_slice(arm)
            if box.contains(target[joints]):
                continue
            # Bisect along the step for the box's boundary (none of it if the arm is out).
            start, delta = last[joints], target[joints] - last[joints]
            good, bad = 0.0, 1.0
            if box.contains(start):
                for _ in range(BISECTION_STEPS):
                    mid = (good + bad) / 2.0
                    good, bad = (mid, bad) if box.contains(start + mid * delta) else (good, mid)
            target[joints] = start + good * delta
            changed = True
        return changed

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """Settings and counts: steps filtered, steps changed, steps held, per check."""
        return {
            "enabled": self.config.enabled,
            "mode": self.config.mode,
            "steps": self.steps,
            "intervened_steps": self.intervened_steps,
            "held_steps": self.held_steps,
            "interventions": dict(self.counts),
        }


def combine_reports(reports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The counts of several filters' reports (e.g. one per rollout) added up."""
    if not reports:
        return {}
    total = {**reports[0], "interventions": dict.fromkeys(CHECKS, 0)}
    for key in ("steps", "intervened_steps", "held_steps"):
        total[key] = sum(r[key] for r in reports)
    for report in reports:
        for name, count in report["interventions"].items():
            total["interventions"][name] += count
    return total
