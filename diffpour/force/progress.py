"""Held mass of both arms and the pour's progress from joint torques, step by step.

Per arm and recorded step: the load torque (:mod:`diffpour.force.load`; by default the
control period replayed with the servo model), then the mass at the TCP that explains it
best over the last ``window`` steps (:func:`diffpour.force.payload.estimate_payload`). A step
is a measurement when the arm's gripper is closed and that fit leaves at most
``max_fit_residual`` [Nm] RMS unexplained: other forces (the source pressing on the target's
rim at the end of a pour, a container pushed along the table) leave more. Between
measurements the held mass keeps its last measured value; an open gripper holds nothing.

The pour's progress: once the left arm (it pours) has lifted the source, the fill is measured
over ``reference_s`` after ``reference_delay_s``: the left's held mass less the empty source
container, the right's held mass (the empty target) as its baseline. From then on the poured
fraction is the left's loss and the right's gain, each divided by the fill, averaged where
both arms measure, clipped to [0, 1]; rho (thesis equation 4.1) is the left's held mass over
its mass at the reference.

Everything here uses the steps up to the current one only, so :class:`ProgressTracker` gives
the same values offline over a recorded episode (:func:`pour_progress`) and online, step by
step, in a rollout or on the policy server.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import numpy as np

from diffpour.common.schema import (
    ARMS,
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    ROBOT_STATE_DIM,
    arm_joint_slice,
    commands_sent,
    gripper_column,
)
from diffpour.force.gravity import DualArmModel, default_model
from diffpour.force.load import check_load_method
from diffpour.force.payload import MODES, estimate_payload
from diffpour.force.servo import ServoRecording, ServoReplay
from diffpour.force.wrench import pouring_ratio

# Raised whenever a change to the estimate (here or in the modules it uses) changes its values,
# so that values kept from an earlier version are computed again.
PROGRESS_VERSION = 1


@dataclass(frozen=True)
class ProgressConfig:
    """Settings of the held-mass and progress estimate (``progress:`` in conf/segment.yaml)."""

    load: str = "servo"  # gravity | servo (see diffpour.force.load)
    control_hz: float = 10.0  # the recording's servo: PouringEnvConfig.control_hz
    interpolate_targets: bool = False  # PouringEnvConfig.interpolate_targets
    lowpass_hz: float | None = 20.0  # PouringEnvConfig.torque_lowpass_hz
    iterations: int = 3  # Gauss-Newton iterations per control period
    carry_payload: bool = True  # the servo replay carries the last held mass's inertia
    mode: str = "point"  # point | free_com (diffpour.force.payload)
    window: int = 3  # steps per mass fit, the current one and those before it
    max_fit_residual: float = 0.2  # [Nm] RMS misfit above which a step is no measurement
    min_sensitivity: float = 0.5  # [Nm/kg] below: the pose cannot see the mass
    gripper_closed: float = 0.5  # gripper command from which the arm may hold something
    lift_fraction: float = 0.5  # of the source container: the left arm has lifted it
    reference_delay_s: float = 1.0  # after the lift, before the fill is measured
    reference_s: float = 1.0  # how long the fill is measured, in steps slower than:
    reference_speed: float = 0.05  # [rad/s] the left arm's fastest joint, between two steps
    source_container_mass: float = 0.12  # [kg] the empty source (a dataset's attrs)
    target_container_mass: float = 0.12  # [kg] the empty target

    def __post_init__(self) -> None:
        if self.load not in ("gravity", "servo"):
            check_load_method(self.load)
            raise ValueError("progress load must be 'gravity' or 'servo' (step by step; "
                             f"'inverse' differences whole episodes), found {self.load!r}")
        if self.mode not in MODES:
            raise ValueError(f"progress mode must be one of {MODES}, found {self.mode!r}")
        if int(self.window) < 1:
            raise ValueError(f"progress window must be >= 1 step, found {self.window!r}")
        for name in ("max_fit_residual", "reference_delay_s", "min_sensitivity",
                     "reference_speed"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"progress {name} must be >= 0, found {getattr(self, name)!r}")
        for name in ("reference_s", "source_container_mass", "target_container_mass"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"progress {name} must be > 0, found {getattr(self, name)!r}")
        if not 0 < self.lift_fraction <= 1 or not 0 < self.gripper_closed <= 1:
            raise ValueError("progress lift_fraction and gripper_closed must be in (0, 1], "
                             f"found {self.lift_fraction!r} and {self.gripper_closed!r}")
        ServoRecording(self.control_hz, self.interpolate_targets, self.lowpass_hz,
                       self.iterations)  # validates the rest

    @classmethod
    def from_mapping(cls, cfg: Mapping | None, **overrides) -> ProgressConfig:
        """From a dict / OmegaConf node (unknown keys refused), then ``overrides`` (e.g. the
        container masses a dataset records)."""
        values = {**dict(cfg or {}), **overrides}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown progress config keys {unknown}; known: {sorted(known)}")
        return cls(**values)

    @property
    def recording(self) -> ServoRecording:
        return ServoRecording(self.control_hz, self.interpolate_targets, self.lowpass_hz,
                              self.iterations)

    def to_dict(self) -> dict:
        return asdict(self)


def servo_settings(recording: Mapping) -> dict:
    """The settings a simulated store's ``torque_recording`` attribute fixes (the servo and
    filter that shaped its torque, :func:`diffpour.sim.collect.torque_recording`)."""
    lowpass = recording["torque_lowpass_hz"]
    return {"control_hz": float(recording["control_hz"]),
            "interpolate_targets": bool(recording["interpolate_targets"]),
            "lowpass_hz": None if lowpass is None else float(lowpass)}


@dataclass
class PourProgress:
    """The estimate over an episode."""

    held_mass: np.ndarray  # (T, 2) [kg], left and right
    measured: np.ndarray  # bool (T, 2): a fresh measurement at this step
    poured_fraction: np.ndarray  # (T,) in [0, 1]; 0 until the fill is known
    rho: np.ndarray  # (T,) equation 4.1 from the left's held mass; NaN until the fill is known
    load_torque: np.ndarray  # (T, 14) [Nm]
    fill_mass: float  # [kg] NaN if never measured
    reference: tuple[int, int] | None  # steps [start, stop) of the fill's measurement


class _ArmMass:
    """One arm's held mass, step by step."""

    def __init__(self, arm: str, model: DualArmModel, cfg: ProgressConfig):
        self.arm, self.cfg = arm, cfg
        self.arm_model = model.arms[arm]
        self.joints = arm_joint_slice(arm)
        self.servo = ServoReplay(self.arm_model, cfg.recording) if cfg.load == "servo" else None

    def reset(self, state: np.ndarray, torque: np.ndarray) -> None:
        self.loads: deque = deque(maxlen=int(self.cfg.window))
        self.poses: deque = deque(maxlen=int(self.cfg.window))
        self.mass = 0.0
        if self.servo is not None:
            self.servo.reset(state[self.joints], torque[self.joints],
                             state[gripper_column(self.arm)])
            self._load = np.full(JOINTS_PER_ARM, np.nan)  # the first step ends no period
        else:
            self._load = self._gravity_load(state, torque)

    def _gravity_load(self, state, torque) -> np.ndarray:
        # load_torque's "gravity" for one step, but only this arm's model: this runs per step
        return torque[self.joints] - self.arm_model.gravity_torque(
            state[self.joints], state[gripper_column(self.arm)])

    def update(self, state: np.ndarray, torque: np.ndarray,
               previous_action: np.ndarray | None) -> tuple[float, bool, np.ndarray]:
        """(held mass, measured, load torque) at this step."""
        grip = float(state[gripper_column(self.arm)])
        if previous_action is None:  # the episode's first step
            load = self._load
        elif self.servo is not None:
            load = self.servo.update(state[self.joints], torque[self.joints],
                                     previous_action[self.joints], grip,
                                     self.mass if self.cfg.carry_payload else 0.0)
        else:
            load = self._gravity_load(state, torque)
        measured = False
        if grip < self.cfg.gripper_closed:
            self.mass = 0.0
        if np.all(np.isfinite(load)):
            self.loads.append(load)
            self.poses.append(state[self.joints])
            fit = estimate_payload(np.array(self.loads), np.array(self.poses),
                                   self.arm_model, self.cfg.mode, window=len(self.loads),
                                   min_sensitivity=self.cfg.min_sensitivity, trailing=True)
            mass, misfit = fit.mass[-1], fit.fit_residual[-1]
            if (grip >= self.cfg.gripper_closed and np.isfinite(mass)
                    and misfit <= self.cfg.max_fit_residual):
                self.mass, measured = float(max(mass, 0.0)), True
        return self.mass, measured, load


class ProgressTracker:
    """Held masses, poured fraction and rho, one recorded step at a time (see the module
    docstring): :meth:`reset` with an episode's first step, then :meth:`update` with each
    later step and the action that followed the step before it."""

    def __init__(self, cfg: ProgressConfig | None = None, model: DualArmModel | None = None):
        self.cfg = cfg or ProgressConfig()
        model = model or default_model()
        self.arms = {arm: _ArmMass(arm, model, self.cfg) for arm in ARMS}
        rate = self.cfg.control_hz
        self._delay = int(round(self.cfg.reference_delay_s * rate))
        self._length = max(1, int(round(self.cfg.reference_s * rate)))

    def reset(self, robot_state: np.ndarray, joint_torque: np.ndarray) -> dict:
        self.step = -1
        self.lifted_at: int | None = None
        self.samples: list[tuple[int, float, float]] = []  # (step, left, right)
        self.reference: tuple[int, int] | None = None
        self.fill = float("nan")
        self.baseline = (float("nan"), float("nan"))
        self.fraction = 0.0
        state, torque = _step_arrays(robot_state, joint_torque)
        self._left_q = state[arm_joint_slice("left")]
        for arm in self.arms.values():
            arm.reset(state, torque)
        return self.update(robot_state, joint_torque, None)

    def update(self, robot_state: np.ndarray, joint_torque: np.ndarray,
               previous_action: np.ndarray | None) -> dict:
        """The estimate at this step: ``held_mass`` (2,) [kg], ``measured`` (2,),
        ``poured_fraction``, ``rho`` and the ``load_torque`` (14,)."""
        if not hasattr(self, "step"):
            raise RuntimeError("ProgressTracker.update before reset: start the episode first")
        state, torque = _step_arrays(robot_state, joint_torque)
        action = None
        if previous_action is not None:
            action = np.asarray(previous_action, dtype=np.float64).reshape(-1)
            if len(action) < N_ARM_JOINTS or not np.all(np.isfinite(action[:N_ARM_JOINTS])):
                raise ValueError(f"previous_action must hold {N_ARM_JOINTS} finite joint "
                                 f"targets first, found {action!r}")
        self.step += 1
        results = [arm.update(state, torque, action) for arm in self.arms.values()]
        masses = np.array([r[0] for r in results])
        measured = np.array([r[1] for r in results])
        left_q = state[arm_joint_slice("left")]
        speed = np.max(np.abs(left_q - self._left_q)) * self.cfg.control_hz
        self._left_q = left_q
        self._follow_reference(masses, measured, speed)
        rho = float("nan")
        if np.isfinite(self.fill):
            self.fraction = self._fraction(masses, state)
            rho = float(pouring_ratio(masses[0], self.cfg.source_container_mass, self.fill))
        return {"held_mass": masses, "measured": measured,
                "poured_fraction": self.fraction, "rho": rho,
                "load_torque": np.concatenate([r[2] for r in results])}

    def _follow_reference(self, masses: np.ndarray, measured: np.ndarray,
                          speed: float) -> None:
        """Detect the lift, collect the reference from slow steps that measure, then fix
        the fill."""
        cfg = self.cfg
        if self.lifted_at is None:
            if measured[0] and masses[0] >= cfg.lift_fraction * cfg.source_container_mass:
                self.lifted_at = self.step
            return
        if self.reference is not None or self.step < self.lifted_at + self._delay:
            return
        if measured.all() and speed <= cfg.reference_speed:
            self.samples.append((self.step, masses[0], masses[1]))
        if len(self.samples) >= self._length:
            steps, left, right = np.array(self.samples).T
            left, right = np.median(left), np.median(right)
            self.reference = (int(steps[0]), int(steps[-1]) + 1)
            self.baseline = (float(left), float(right))
            fill = left - cfg.source_container_mass
            self.fill = float(fill) if fill > 0 else float("nan")

    def _fraction(self, masses: np.ndarray, state: np.ndarray) -> float:
        """The left's loss and the right's gain over the fill, where each arm holds."""
        cfg = self.cfg
        holding = [state[gripper_column(arm)] >= cfg.gripper_closed for arm in ARMS]
        parts = []
        if holding[0]:
            parts.append((self.baseline[0] - masses[0]) / self.fill)
        if holding[1] and masses[1] >= cfg.lift_fraction * cfg.target_container_mass:
            parts.append((masses[1] - self.baseline[1]) / self.fill)
        if not parts:
            return self.fraction
        return float(np.clip(np.mean(parts), 0.0, 1.0))


def _step_arrays(robot_state, joint_torque) -> tuple[np.ndarray, np.ndarray]:
    state = np.asarray(robot_state, dtype=np.float64).reshape(-1)
    torque = np.asarray(joint_torque, dtype=np.float64).reshape(-1)
    if state.shape != (ROBOT_STATE_DIM,) or torque.shape != (N_ARM_JOINTS,):
        raise ValueError(f"a step needs robot_state ({ROBOT_STATE_DIM},) and joint_torque "
                         f"({N_ARM_JOINTS},), found {state.shape} and {torque.shape}")
    if not (np.all(np.isfinite(state)) and np.all(np.isfinite(torque))):
        raise ValueError("robot_state and joint_torque must be finite")
    return state, torque


def pour_progress(episode: Mapping[str, np.ndarray], cfg: ProgressConfig | None = None,
                  model: DualArmModel | None = None) -> PourProgress:
    """The tracker run over a recorded episode (``robot_state``, ``joint_torque`` and, for
    the servo replay, ``action`` and a perturbed demonstration's ``command_offset``)."""
    cfg = cfg or ProgressConfig()
    missing = [k for k in ("robot_state", "joint_torque") if k not in episode]
    if cfg.load == "servo" and "action" not in episode:
        missing.append("action")
    if missing:
        raise ValueError(f"pour_progress needs the episode keys {missing}; found "
                         f"{sorted(episode)}")
    state = np.asarray(episode["robot_state"], dtype=np.float64)
    torque = np.asarray(episode["joint_torque"], dtype=np.float64)
    action = np.asarray(commands_sent(episode) if "action" in episode else state,
                        dtype=np.float64)
    n = len(state)
    if n == 0 or len(torque) != n or len(action) != n:
        raise ValueError(f"robot_state, joint_torque and action must have the same number "
                         f"(>= 1) of steps, found {len(state)}, {len(torque)}, {len(action)}")
    tracker = ProgressTracker(cfg, model)
    out = {"held_mass": np.zeros((n, 2)), "measured": np.zeros((n, 2), dtype=bool),
           "poured_fraction": np.zeros(n), "rho": np.full(n, np.nan),
           "load_torque": np.zeros((n, N_ARM_JOINTS))}
    for t in range(n):
        step = (tracker.reset(state[0], torque[0]) if t == 0
                else tracker.update(state[t], torque[t], action[t - 1]))
        for key, value in out.items():
            value[t] = step[key]
    return PourProgress(fill_mass=tracker.fill, reference=tracker.reference, **out)
