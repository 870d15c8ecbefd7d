"""External joint torque of a position-servoed arm from its 10 Hz recording.

The simulator drives each joint with a position servo that adds the arm's own gravity,
tau = clip(g(q) + Kp (u - q) - Kv qd, +-limit), and records tau through a first-order
low-pass (``diffpour/sim/assets/iiwa7.xml``, ``PouringEnvConfig``). The target u jumps at
every control period (or ramps over it with ``interpolate_targets``), so inside a period the
arm runs through a fast transient and the recorded instants see it. Inverse dynamics on 10 Hz
finite differences of q cannot remove that torque: on one arm sweeping slowly with 0.3 kg at
its TCP and held targets, it leaves the same ~7 / 9 Nm RMS on A1 / A2 as the gravity residual,
where this replay leaves ~0.2 (the arm of ``tests/force_helpers.py``; the load torque test
of ``tests/test_force_progress.py`` checks it).

Instead each control period is replayed with the model: starting from the recorded q, the
recorded torque and the joint speed the previous period ended with (the arm rests at the
first step), the period is stepped over the physics substeps with the servo (its torque
limits included), the low-pass, the arm's inertia M(q) and Coriolis torque from the MuJoCo
model and the simulator's integrator (semi-implicit Euler, the servo's damping taken
implicitly where its torque is not clipped). The constant external torque w over the period
that makes the replay end at the recorded q and torque is found by Gauss-Newton (7 unknowns,
14 equations per arm). What stays in w besides the load: joint friction (the model's
``frictionloss``, 0.1 Nm), the torque noise, and the load's own change inside a period (a held
container's inertia while the arm jerks).

The result is the load torque, -w: the torque the actuators carry for the environment's
forces, the quantity ``tau - g(q)`` approximates for a payload held still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from diffpour.common.schema import JOINTS_PER_ARM
from diffpour.force.gravity import ARM_JOINT_NAMES, ArmModel

# Joint speed [rad/s] below which the model's Coulomb friction (frictionloss) is taken as a
# steep damper, as the simulator's soft friction constraint behaves.
STICK_SPEED = 0.01


@dataclass(frozen=True)
class ServoRecording:
    """How the recording's servo ran: the simulator's settings (``PouringEnvConfig``)."""

    control_hz: float = 10.0
    interpolate_targets: bool = False
    lowpass_hz: float | None = 20.0  # null: the torque was recorded unfiltered
    iterations: int = 3  # relinearizations per control period

    def __post_init__(self) -> None:
        if not self.control_hz > 0:
            raise ValueError(f"servo control_hz must be > 0 [Hz], found {self.control_hz}")
        if self.lowpass_hz is not None and not self.lowpass_hz > 0:
            raise ValueError(f"servo lowpass_hz must be > 0 [Hz] or null, found "
                             f"{self.lowpass_hz}")
        if self.iterations < 1:
            raise ValueError(f"servo iterations must be >= 1, found {self.iterations}")


class ServoReplay:
    """One arm's servo and dynamics, read from its MuJoCo model (an :class:`ArmModel`)."""

    def __init__(self, arm_model: ArmModel, recording: ServoRecording | None = None):
        self.arm = arm_model
        self.recording = recording or ServoRecording()
        m = arm_model.model
        actuators = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
                     for n in ARM_JOINT_NAMES]
        if min(actuators) < 0:
            raise ValueError(f"arm model {arm_model.xml_path} has no position actuators "
                             f"{list(ARM_JOINT_NAMES)}")
        self.kp = m.actuator_gainprm[actuators, 0].copy()
        self.kv = -m.actuator_biasprm[actuators, 2].copy()
        joints = [m.joint(n).id for n in ARM_JOINT_NAMES]
        self.limit = np.where(m.jnt_actfrclimited[joints], m.jnt_actfrcrange[joints, 1], np.inf)
        self.joint_range = m.jnt_range[joints].copy()
        self.damping = m.dof_damping[arm_model.dof_ids].copy()
        self.friction = m.dof_frictionloss[arm_model.dof_ids].copy()
        self.dt = float(m.opt.timestep)
        self.n_substeps = max(1, round(1.0 / (self.recording.control_hz * self.dt)))
        fc = self.recording.lowpass_hz
        self.alpha = 1.0 if fc is None else self.dt / (self.dt + 1.0 / (2.0 * math.pi * fc))
        self._mass = np.zeros((m.nv, m.nv))
        self._block = np.ix_(arm_model.dof_ids, arm_model.dof_ids)
        self._bias = np.zeros(m.nv)

    def _at(self, q: np.ndarray, gripper: float) -> tuple[np.ndarray, np.ndarray]:
        """Place the arm at q: its inertia M(q) (7, 7) and gravity torque g(q) (7,)."""
        arm, m, d = self.arm, self.arm.model, self.arm.data
        arm._set_state(q, gripper)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_makeM(m, d)
        mujoco.mj_fullM(m, d, self._mass)
        return self._mass[self._block].copy(), self._rne(np.zeros(JOINTS_PER_ARM))

    def _rne(self, v: np.ndarray) -> np.ndarray:
        """Coriolis + gravity torque at the placed q and joint speed v."""
        arm, m, d = self.arm, self.arm.model, self.arm.data
        d.qvel[arm.dof_ids] = v
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        return self._bias[arm.dof_ids].copy()

    def _targets(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The servo's set point at each substep of a period (n, 7)."""
        n = self.n_substeps
        if not self.recording.interpolate_targets:
            return np.broadcast_to(target, (n, JOINTS_PER_ARM))
        ramp = (np.arange(1, n + 1) / n)[:, None]
        return start + ramp * (target - start)

    def _implicit(self, mass: np.ndarray, free: np.ndarray, sticking: np.ndarray,
                  cache: dict) -> np.ndarray:
        """(M + dt (Kv + D + friction slope))^-1: the servo's damping only where its torque
        is not clipped, the friction's where the joint sticks."""
        key = free.tobytes() + sticking.tobytes()
        if key not in cache:
            slope = self.kv * free + self.damping + sticking * self.friction / STICK_SPEED
            cache[key] = np.linalg.inv(mass + self.dt * np.diag(slope))
        return cache[key]

    def _period(self, q0, h0, q1, h1, g0, g1, mass, weight, setpoints, v0, w):
        """External torque w over one period (Gauss-Newton from the guess ``w``) and the
        joint speed at its end, from the speed ``v0`` at its start; the arm is placed at its
        end q1, where g1, the inertia ``mass`` and the held payload's ``weight`` (the joint
        torque its weight exerts) were taken."""
        kp, kv, damping, dt, alpha = self.kp, self.kv, self.damping, self.dt, self.alpha
        eye = np.eye(JOINTS_PER_ARM)
        cache: dict = {}
        path = q1 - q0
        length = float(path @ path)
        for _ in range(self.recording.iterations):
            q, v, h = q0.copy(), v0.copy(), h0.copy()
            # sensitivities of q, v, h to w
            dq, dv, dh = (np.zeros((JOINTS_PER_ARM, JOINTS_PER_ARM)) for _ in range(3))
            for u in setpoints:
                # gravity along the period's path; Coriolis with the inertia of its end
                share = min(max(float((q - q0) @ path) / length, 0.0), 1.0) if length else 0.0
                gravity = g0 + share * (g1 - g0)
                coriolis = self._rne(v) - g1
                command = gravity + kp * (u - q) - kv * v
                free = np.abs(command) <= self.limit
                a = np.where(free, command, np.copysign(self.limit, command))
                da = free[:, None] * (-kp[:, None] * dq - kv[:, None] * dv)
                h = h + alpha * (a - h)
                dh = dh + alpha * (da - dh)
                # Coulomb friction, linear (and taken implicitly) below STICK_SPEED
                sticking = np.abs(v) < STICK_SPEED
                friction = self.friction * np.where(sticking, v / STICK_SPEED, np.sign(v))
                dfriction = (sticking * self.friction / STICK_SPEED)[:, None] * dv
                implicit = self._implicit(mass, free, sticking, cache)
                v = v + dt * implicit @ (a - gravity - coriolis - damping * v - friction
                                         + weight + w)
                dv = dv + dt * implicit @ (da - damping[:, None] * dv - dfriction + eye)
                q = q + dt * v
                dq = dq + dt * dv
            # position errors weighed as the servo torque they would cause
            jac = np.vstack([kp[:, None] * dq, dh])
            err = np.concatenate([kp * (q1 - q), h1 - h])
            step = np.linalg.lstsq(jac, err, rcond=None)[0]
            w = w + step
            if np.max(np.abs(step)) < 1e-4:
                break
        return w, v + dv @ step

    def reset(self, q: np.ndarray, torque: np.ndarray, gripper: float = 0.0) -> None:
        """Start an episode at its first recorded step, with the arm at rest there."""
        q = _arm_vector(q, "q")
        self._last = (q, _arm_vector(torque, "torque"), self._at(q, gripper)[1])
        self._speed = np.zeros(JOINTS_PER_ARM)
        self._external = np.zeros(JOINTS_PER_ARM)
        self._setpoint = q  # the set point before the first target: where the arm rests

    def update(self, q: np.ndarray, torque: np.ndarray, target: np.ndarray,
               gripper: float = 0.0, payload: float = 0.0) -> np.ndarray:
        """The load torque (7,) over the period that ended at this recorded step: q and the
        torque recorded now, ``target`` the joint targets sent at the previous step (the
        action that followed it), ``gripper`` the gripper command now. ``payload`` [kg]: a
        mass believed held at the TCP (e.g. the last estimate), whose inertia the replay
        carries; its weight is part of the load torque returned."""
        if not hasattr(self, "_last"):
            raise RuntimeError("ServoReplay.update before reset: start the episode first")
        q, torque = _arm_vector(q, "q"), _arm_vector(torque, "torque")
        # the robot's controller clips targets beyond the joint limits, as the simulator does
        target = np.clip(_arm_vector(target, "target"), *self.joint_range.T)
        if not np.isfinite(payload) or payload < 0:
            raise ValueError(f"payload must be a mass >= 0 [kg], found {payload!r}")
        q0, h0, g0 = self._last
        jac, _, _ = self.arm.point_jacobians(q)
        weight = payload * jac.T @ self.arm.model.opt.gravity
        mass, gravity = self._at(q, gripper)  # places the arm at q for the replay
        mass = mass + payload * jac.T @ jac
        self._external, self._speed = self._period(
            q0, h0, q, torque, g0, gravity, mass, weight,
            self._targets(self._setpoint, target), self._speed, self._external)
        self._last = (q, torque, gravity)
        self._setpoint = target
        return -self._external - weight

    def estimate(self, q: np.ndarray, torque: np.ndarray, targets: np.ndarray,
                 gripper: np.ndarray | None = None) -> np.ndarray:
        """Load torque (T, 7) per step of one episode, over the period that ended there (NaN
        at the first step, which ends none): joint positions q (T, 7), recorded torque
        (T, 7), the joint targets sent at each step (T, 7; the action that followed the step)
        and the gripper command (T,) (default open); no payload is carried
        (:class:`diffpour.force.progress.ProgressTracker` carries its estimate)."""
        q = np.asarray(q, dtype=np.float64)
        torque = np.asarray(torque, dtype=np.float64)
        targets = np.asarray(targets, dtype=np.float64)
        for name, value in (("torque", torque), ("targets", targets)):
            if value.shape != q.shape or q.ndim != 2 or q.shape[1] != JOINTS_PER_ARM:
                raise ValueError(f"q and {name} must both be (T, {JOINTS_PER_ARM}), found "
                                 f"{q.shape} and {value.shape}")
        grip = np.zeros(len(q)) if gripper is None else np.asarray(gripper, dtype=np.float64)
        if grip.shape != (len(q),):
            raise ValueError(f"gripper must be ({len(q)},), found {grip.shape}")
        load = np.full(q.shape, np.nan)
        self.reset(q[0], torque[0], grip[0])
        for t in range(1, len(q)):
            load[t] = self.update(q[t], torque[t], targets[t - 1], grip[t])
        return load


def _arm_vector(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (JOINTS_PER_ARM,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be {JOINTS_PER_ARM} finite values, found {x!r}")
    return x
