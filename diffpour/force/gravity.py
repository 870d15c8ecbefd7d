"""Gravity torque and inverse dynamics of the iiwa 7 from the project's MuJoCo model.

The raw joint torque of the iiwa (and of the simulator, which writes the actuator torque with
the arm's gravity included) is dominated by the arm's own weight. Subtracting the model's
gravity torque tau_grav(q) leaves a residual that shows the load and the interaction:

    tau_res = tau_raw - tau_grav(q)

The model is ``diffpour/sim/assets/iiwa7.xml`` (one arm with its gripper, base upright). The
tool on each flange is the simulator's gripper unless another is given (``diffpour.force.tool``:
a bare flange, or a lab's tool by mass, centre of mass and inertia). The dual-arm arrays follow
the dataset schema: robot_state = left q1..q7, right q1..q7, left gripper, right gripper (0 open
.. 1 closed); joint_torque = left tau1..tau7, right tau1..tau7.

``residual_torque(robot_state, joint_torque)`` is the entry point the dataset uses for
``torque_representation="residual"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from diffpour.common.schema import (
    ARMS,
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    ROBOT_STATE_DIM,
    arm_joint_slice,
    gripper_column,
)
from diffpour.force.tool import SIM_GRIPPER, Tool, ToolSetting

ARM_XML = Path(__file__).resolve().parents[1] / "sim" / "assets" / "iiwa7.xml"
ARM_JOINT_NAMES = tuple(f"A{k}" for k in range(1, JOINTS_PER_ARM + 1))
FINGER_JOINT_NAMES = ("finger_left", "finger_right")
FLANGE_SITE = "flange"
TCP_SITE = "tcp"
FLANGE_BODY = "link_7"
SIM_GRIPPER_BODY = "gripper"


@dataclass(frozen=True)
class Payload:
    """A point mass rigidly held by the arm, ``offset`` [m] from the flange in flange axes."""

    mass: float
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not np.isfinite(self.mass) or self.mass < 0:
            raise ValueError(f"payload mass must be a finite value >= 0 [kg], found {self.mass}")
        if len(self.offset) != 3:
            raise ValueError(f"payload offset must be (x, y, z) [m], found {self.offset}")


def _as_batch(x: np.ndarray, width: int, name: str) -> tuple[np.ndarray, bool]:
    """(T, width) float64 view of ``x``; also says whether ``x`` was a single row."""
    x = np.asarray(x, dtype=np.float64)
    single = x.ndim == 1
    x = x.reshape(1, -1) if single else x
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"{name} must be ({width},) or (T, {width}), found shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or Inf")
    return x, single


class ArmModel:
    """One iiwa 7 with its tool: gravity torque, inverse dynamics, point Jacobians.

    ``tool`` is the simulator's gripper (default), None (bare flange) or a
    :class:`~diffpour.force.tool.Tool`; ``payload`` adds a point mass at the flange (e.g. a
    held container); ``base_quat`` (w, x, y, z) is the orientation of the arm's base in the
    world, for arms not mounted upright.
    """

    def __init__(self, xml_path: str | Path | None = None, payload: Payload | None = None,
                 base_quat=(1.0, 0.0, 0.0, 0.0), tool: ToolSetting = SIM_GRIPPER):
        self.xml_path = Path(xml_path) if xml_path is not None else ARM_XML
        if not self.xml_path.is_file():
            raise FileNotFoundError(f"arm model {self.xml_path} does not exist")
        if tool is not None and tool != SIM_GRIPPER and not isinstance(tool, Tool):
            raise ValueError(f"tool: expected {SIM_GRIPPER!r}, None or a Tool, found {tool!r}")
        spec = mujoco.MjSpec.from_file(str(self.xml_path))
        self.tool = tool
        self.payload = payload
        if tool != SIM_GRIPPER:
            self._replace_gripper(spec, tool)
        if payload is not None and payload.mass > 0:
            self._attach(spec, "payload", payload.mass, payload.offset)
        self.model = spec.compile()
        # The model's own gravity compensation and constraints (joint friction, the finger
        # coupling) are servo details of the simulator, not rigid-body dynamics.
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        gravity_world = np.array(self.model.opt.gravity, dtype=np.float64)
        self.gravity = float(np.linalg.norm(gravity_world))
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, np.asarray(base_quat, dtype=np.float64)
                            / np.linalg.norm(base_quat))
        # gravity as seen from the arm's base frame
        self.model.opt.gravity[:] = rotation.reshape(3, 3).T @ gravity_world
        self.data = mujoco.MjData(self.model)
        self.qpos_ids = self._joint_addresses(ARM_JOINT_NAMES, self.model.jnt_qposadr)
        self.dof_ids = self._joint_addresses(ARM_JOINT_NAMES, self.model.jnt_dofadr)
        self.finger_qpos_ids = self._joint_addresses(FINGER_JOINT_NAMES, self.model.jnt_qposadr,
                                                     required=False)
        self.finger_travel = np.array(
            [self.model.joint(n).range[1] for n in FINGER_JOINT_NAMES
             if self._has_joint(n)], dtype=np.float64)
        self.flange_site = self.model.site(FLANGE_SITE).id
        self.tcp_offset = self._tcp_offset()

    def _flange_pos(self, spec: mujoco.MjSpec) -> np.ndarray:
        flange = spec.site(FLANGE_SITE)
        if flange is None:
            raise ValueError(f"{self.xml_path} has no site {FLANGE_SITE!r} to attach a body to")
        return np.asarray(flange.pos, dtype=np.float64)

    def _attach(self, spec: mujoco.MjSpec, name: str, mass: float, com, inertia=None) -> None:
        """A rigid body of ``mass`` with its centre of mass ``com`` [m] from the flange
        (flange axes); ``inertia`` 3x3 about the centre of mass (None: a point mass)."""
        if inertia is None:
            inertia = np.eye(3) * 1e-7  # MuJoCo wants a positive inertia; too small to matter
        i = np.asarray(inertia, dtype=np.float64)
        spec.body(FLANGE_BODY).add_body(
            name=name, pos=(self._flange_pos(spec) + np.asarray(com)).tolist(), mass=float(mass),
            ipos=[0.0, 0.0, 0.0], iquat=[1.0, 0.0, 0.0, 0.0],
            fullinertia=[i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]],
            explicitinertial=True)

    def _replace_gripper(self, spec: mujoco.MjSpec, tool: Tool | None) -> None:
        """Take the simulator's gripper off the flange and put ``tool`` (None: nothing) on."""
        gripper = spec.body(SIM_GRIPPER_BODY)
        if gripper is not None:
            spec.delete(gripper)  # with its fingers, their joints, actuator and TCP site
        if tool is None:
            return
        if tool.mass > 0:
            self._attach(spec, "tool", tool.mass, tool.com, tool.inertia_matrix())
        tcp = self._flange_pos(spec) + np.asarray(tool.tcp, dtype=np.float64)
        spec.body(FLANGE_BODY).add_site(name=TCP_SITE, pos=tcp.tolist())

    def _has_joint(self, name: str) -> bool:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0

    def _joint_addresses(self, names, table, required: bool = True) -> np.ndarray:
        missing = [n for n in names if not self._has_joint(n)]
        if missing and required:
            raise ValueError(f"arm model {self.xml_path} lacks joints {missing}")
        return np.array([table[self.model.joint(n).id] for n in names if self._has_joint(n)],
                        dtype=np.int64)

    def _tcp_offset(self) -> np.ndarray:
        """TCP position in flange axes (where a grasped object sits), zero if no TCP site."""
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE) < 0:
            return np.zeros(3)
        self._set_state(np.zeros(JOINTS_PER_ARM), None)
        mujoco.mj_kinematics(self.model, self.data)
        flange_rot = self.data.site_xmat[self.flange_site].reshape(3, 3)
        delta = self.data.site(TCP_SITE).xpos - self.data.site_xpos[self.flange_site]
        return flange_rot.T @ delta

    def _set_state(self, q: np.ndarray, gripper: float | None, qvel=None, qacc=None) -> None:
        self.data.qpos[self.qpos_ids] = q
        if len(self.finger_qpos_ids):
            closed = 0.0 if gripper is None else float(np.clip(gripper, 0.0, 1.0))
            self.data.qpos[self.finger_qpos_ids] = closed * self.finger_travel
        self.data.qvel[:] = 0.0
        self.data.qacc[:] = 0.0
        if qvel is not None:
            self.data.qvel[self.dof_ids] = qvel
        if qacc is not None:
            self.data.qacc[self.dof_ids] = qacc

    def gravity_torque(self, q: np.ndarray, gripper: np.ndarray | None = None) -> np.ndarray:
        """tau_grav(q) [Nm]: the joint torque that holds the arm still; q (7,) or (T, 7)."""
        q, single = _as_batch(q, JOINTS_PER_ARM, "q")
        grip = self._gripper_batch(gripper, len(q))
        out = np.empty_like(q)
        for t in range(len(q)):
            self._set_state(q[t], grip[t])
            mujoco.mj_forward(self.model, self.data)
            out[t] = self.data.qfrc_bias[self.dof_ids]
        return out[0] if single else out

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                         gripper: np.ndarray | None = None) -> np.ndarray:
        """M(q) qdd + C(q, qd) qd + g(q) + joint damping [Nm]; arrays (7,) or (T, 7)."""
        q, single = _as_batch(q, JOINTS_PER_ARM, "q")
        qd, _ = _as_batch(qd, JOINTS_PER_ARM, "qd")
        qdd, _ = _as_batch(qdd, JOINTS_PER_ARM, "qdd")
        if not len(q) == len(qd) == len(qdd):
            raise ValueError(f"q, qd, qdd must have the same length, found {len(q)}, {len(qd)}, "
                             f"{len(qdd)}")
        grip = self._gripper_batch(gripper, len(q))
        out = np.empty_like(q)
        for t in range(len(q)):
            self._set_state(q[t], grip[t], qd[t], qdd[t])
            mujoco.mj_inverse(self.model, self.data)
            out[t] = self.data.qfrc_inverse[self.dof_ids]
        return out[0] if single else out

    def tcp_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The TCP's position and the flange's rotation matrix in the base frame, q (7,)."""
        self._set_state(np.asarray(q, dtype=np.float64), None)
        mujoco.mj_kinematics(self.model, self.data)
        rot = self.data.site_xmat[self.flange_site].reshape(3, 3).copy()
        return self.data.site_xpos[self.flange_site] + rot @ self.tcp_offset, rot

    def point_jacobians(self, q: np.ndarray, offset=None):
        """Translational and rotational Jacobians (3, 7) of a point ``offset`` [m] from the
        flange (flange axes; default the TCP), and the point's position in the base frame."""
        q, _ = _as_batch(q, JOINTS_PER_ARM, "q")
        self._set_state(q[0], None)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        offset = self.tcp_offset if offset is None else np.asarray(offset, dtype=np.float64)
        flange_rot = self.data.site_xmat[self.flange_site].reshape(3, 3)
        point = self.data.site_xpos[self.flange_site] + flange_rot @ offset
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        mujoco.mj_jac(self.model, self.data, jacp, jacr, point, self.model.site_bodyid[
            self.flange_site])
        return jacp[:, self.dof_ids], jacr[:, self.dof_ids], point.copy()

    def _gripper_batch(self, gripper, n: int) -> np.ndarray:
        if gripper is None:
            return np.zeros(n)
        grip = np.broadcast_to(np.asarray(gripper, dtype=np.float64).reshape(-1), (n,))
        return grip


class DualArmModel:
    """The two arms of the workcell, each an :class:`ArmModel` (both upright by default, each
    with the simulator's gripper unless ``tools`` says otherwise)."""

    def __init__(self, xml_path: str | Path | None = None,
                 payloads: dict[str, Payload] | None = None, base_quats: dict | None = None,
                 tools: dict[str, ToolSetting] | None = None):
        payloads = payloads or {}
        base_quats = base_quats or {}
        tools = tools or {}
        unknown = sorted((set(payloads) | set(base_quats) | set(tools)) - set(ARMS))
        if unknown:
            raise ValueError(f"unknown arms {unknown}; expected {ARMS}")
        self.arms = {arm: ArmModel(xml_path, payloads.get(arm),
                                   base_quats.get(arm, (1.0, 0.0, 0.0, 0.0)),
                                   tools.get(arm, SIM_GRIPPER))
                     for arm in ARMS}

    def gravity_torque(self, robot_state: np.ndarray) -> np.ndarray:
        """tau_grav (T, 14) for robot_state (T, 16) (grippers used) or joint positions (T, 14)."""
        state, single = _robot_state_batch(robot_state)
        out = np.empty((len(state), N_ARM_JOINTS))
        for arm, model in self.arms.items():
            grip = state[:, gripper_column(arm)] if state.shape[1] == ROBOT_STATE_DIM else None
            out[:, arm_joint_slice(arm)] = model.gravity_torque(state[:, arm_joint_slice(arm)],
                                                                grip)
        return out[0] if single else out

    def inverse_dynamics(self, robot_state: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
        """Full inverse dynamics (T, 14) of one episode; velocities and accelerations are
        finite differences of the joint positions over ``timestamps``."""
        state, _ = _robot_state_batch(robot_state)
        t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(t) != len(state):
            raise ValueError(f"timestamps has {len(t)} steps, robot_state {len(state)}")
        if len(t) < 3:
            raise ValueError(f"inverse dynamics needs at least 3 steps, found {len(t)}")
        out = np.empty((len(state), N_ARM_JOINTS))
        for arm, model in self.arms.items():
            q = state[:, arm_joint_slice(arm)]
            qd = np.gradient(q, t, axis=0)
            qdd = np.gradient(qd, t, axis=0)
            grip = state[:, gripper_column(arm)] if state.shape[1] == ROBOT_STATE_DIM else None
            out[:, arm_joint_slice(arm)] = model.inverse_dynamics(q, qd, qdd, grip)
        return out


def _robot_state_batch(robot_state: np.ndarray) -> tuple[np.ndarray, bool]:
    state = np.asarray(robot_state, dtype=np.float64)
    single = state.ndim == 1
    state = state.reshape(1, -1) if single else state
    if state.ndim != 2 or state.shape[1] not in (N_ARM_JOINTS, ROBOT_STATE_DIM):
        raise ValueError(f"robot_state must be (T, {ROBOT_STATE_DIM}) [left q1..q7, right q1..q7, "
                         f"grippers] or (T, {N_ARM_JOINTS}) joint positions, found shape "
                         f"{np.shape(robot_state)}")
    if not np.all(np.isfinite(state)):
        raise ValueError("robot_state contains NaN or Inf")
    return state, single


@lru_cache(maxsize=1)
def default_model() -> DualArmModel:
    """The dual-arm model from the project's iiwa7.xml (built once per process)."""
    return DualArmModel()


def tool_model(tools: dict[str, ToolSetting] | None) -> DualArmModel:
    """The dual-arm model with ``tools`` per arm (built once per distinct setting); None or
    the simulator's gripper on both arms is :func:`default_model`."""
    tools = tools or {}
    key = tuple(tools.get(arm, SIM_GRIPPER) for arm in ARMS)
    return default_model() if key == (SIM_GRIPPER,) * len(ARMS) else _tool_model(key)


@lru_cache(maxsize=8)
def _tool_model(key: tuple[ToolSetting, ...]) -> DualArmModel:
    return DualArmModel(tools=dict(zip(ARMS, key, strict=True)))


def residual_torque(robot_state: np.ndarray, joint_torque: np.ndarray,
                    model: DualArmModel | None = None, dynamics: str = "gravity",
                    timestamps: np.ndarray | None = None) -> np.ndarray:
    """tau_raw - tau_model for every step: robot_state (T, 16) or (T, 14), joint_torque
    (T, 14) -> (T, 14) in joint_torque's float dtype (float32 stays float32).

    ``dynamics="gravity"`` (default) subtracts tau_grav(q) step by step, so any concatenation
    of episodes can be passed at once. ``"inverse"`` subtracts the full inverse dynamics with
    velocities and accelerations differenced over ``timestamps``: pass ONE episode.
    """
    if dynamics not in ("gravity", "inverse"):
        raise ValueError(f"dynamics must be 'gravity' or 'inverse', found {dynamics!r}")
    torque = np.asarray(joint_torque)
    if torque.ndim != 2 or torque.shape[1] != N_ARM_JOINTS:
        raise ValueError(f"joint_torque must be (T, {N_ARM_JOINTS}), found shape {torque.shape}")
    state = np.asarray(robot_state)
    if state.ndim != 2 or len(state) != len(torque):
        raise ValueError(f"robot_state must be (T, {ROBOT_STATE_DIM}) with T = {len(torque)} like "
                         f"joint_torque, found shape {state.shape}")
    model = model or default_model()
    dtype = torque.dtype if np.issubdtype(torque.dtype, np.floating) else np.float64
    if dynamics == "inverse":
        if timestamps is None:
            raise ValueError("dynamics='inverse' needs the episode's timestamps")
        expected = model.inverse_dynamics(state, timestamps)
    else:
        expected = model.gravity_torque(state)
    return (torque.astype(np.float64) - expected).astype(dtype)


TORQUE_REPRESENTATIONS = ("raw", "residual")


def check_torque_representation(representation: str, where: str = "") -> str:
    """``representation`` if it is one of TORQUE_REPRESENTATIONS, else a ValueError."""
    if representation not in TORQUE_REPRESENTATIONS:
        raise ValueError(
            f"{where}torque_representation must be one of {TORQUE_REPRESENTATIONS}, "
            f"found {representation!r}"
        )
    return representation


def torque_observation(robot_state: np.ndarray, joint_torque: np.ndarray,
                       representation: str, model: DualArmModel | None = None) -> np.ndarray:
    """The torque a policy observes: ``raw`` as measured, or ``residual`` (τ − τ_grav(q)).

    Takes one step ((16,), (14,)) or many ((T, 16), (T, 14)). The dataset, the simulated
    rollouts and the policy server all go through here, so a policy sees the same
    representation in training and at run time. ``model``: the arms' gravity model (default
    :func:`default_model`, the simulator's grippers; see :func:`tool_model`).
    """
    check_torque_representation(representation)
    if representation == "raw":
        return np.asarray(joint_torque)
    single = np.ndim(joint_torque) == 1
    state = np.atleast_2d(robot_state)
    residual = residual_torque(state, np.atleast_2d(joint_torque), model)
    return residual[0] if single else residual
