"""Dual-arm pouring environment (gymnasium-style) on MuJoCo.

Action (16,): absolute joint targets left q1..q7, right q1..q7 [rad], then left and right
gripper commands in [0 open, 1 closed], one per control period (10 Hz by default), tracked by
the joint position servos of ``assets/iiwa7.xml``. Each target is held for the whole period,
or, with ``interpolate_targets`` (as the robot's controller interpolates a slow command),
ramped linearly from the previous command over the period's physics steps.

Observation: the ``kuka_pouring`` dataset keys: ``camera_0`` (top), ``camera_1`` (left
wrist), ``camera_2`` (right wrist) uint8 (H, W, 3); ``robot_state`` (16,) = joint angles and
the gripper commands; ``joint_torque`` (14,) = the torque each joint actuator applies
(gravity, inertia and load included, like the iiwa's measured torque) with optional sensor
noise and first-order low-pass filtering; ``ee_wrench`` (12,) = per arm [F, T] estimated
from the torque residual after the arm's own gravity, J^T-pseudo-inverse, base frame, as the
force the environment exerts on the TCP; ``object_state`` (14,) = the source and target
containers' poses [x y z qw qx qy qz] (simulator ground truth, for low-dimensional policies);
``timestamp`` [s].

``info`` holds the ground truth: subtask flags, failure labels, grain counts, object poses
and the expert's phase when one is driving (``set_phase``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import mujoco  # the rendering backend (MUJOCO_GL) is chosen in diffpour/__init__.py
import numpy as np

from diffpour.common import schema
from diffpour.common.schema import ARMS, CAMERAS  # also the expert's, via this module
from diffpour.sim.grains import GrainCounts, count_grains
from diffpour.sim.ik import ArmIK
from diffpour.sim.scene import GRAIN_PARK_Z, SceneConfig, build_model
from diffpour.sim.subtasks import SceneState, SubtaskThresholds, SubtaskTracker

GRASPED = (("left", "source"), ("right", "target"))  # each arm and the container it grasps
FINGER_TRAVEL = 0.025  # [m] per finger, gripper command 1.0
# Maximum joint speeds of the LBR iiwa 7 R800 (data sheet) [rad/s], A1..A7.
JOINT_SPEED_LIMITS = np.radians([98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0])

# Home TCP pose of the right arm (the left one is its mirror image in y).
HOME_TCP = np.array([0.64, -0.30, 0.32])
HOME_PITCH = math.radians(45.0)
_IK_SEED_RIGHT = np.array([0.5, 0.3, -0.4, -1.9, -0.1, 0.15, 0.3])
_MIRROR = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def _ensure_headless_gl() -> None:
    """Use EGL even when mujoco was imported before MUJOCO_GL was set (no display here)."""
    if os.environ.get("DISPLAY") or os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        return
    from mujoco.rendering.classic import gl_context

    if gl_context.GLContext is not None and gl_context.GLContext.__module__.startswith(
        "mujoco.egl"
    ):
        return
    import mujoco.egl

    gl_context.GLContext = mujoco.egl.GLContext


def grasp_rotation(yaw: float, pitch: float) -> np.ndarray:
    """TCP rotation approaching along heading ``yaw``, tilted ``pitch`` downwards.

    z (approach) points forward and down, y (closing) is horizontal, x (wrist camera side)
    points up.
    """
    cp = math.cos(pitch)
    z = np.array([cp * math.cos(yaw), cp * math.sin(yaw), -math.sin(pitch)])
    y = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.column_stack([np.cross(y, z), y, z])


@dataclass
class PouringEnvConfig:
    image_size: tuple[int, int] = (240, 320)
    cameras: tuple[str, ...] = CAMERAS
    control_hz: float = 10.0
    interpolate_targets: bool = False
    torque_noise_std: float = 0.05  # [Nm] per physics step, before the filter
    torque_lowpass_hz: float | None = 20.0
    n_grains: tuple[int, int] = (70, 110)
    fill_mass: tuple[float, float] = (0.10, 0.30)  # [kg], all grains together
    grain_friction: tuple[float, float] = (0.3, 0.7)
    source_region: tuple[tuple[float, float], tuple[float, float]] = ((0.60, 0.70), (0.14, 0.24))
    target_region: tuple[tuple[float, float], tuple[float, float]] = (
        (0.60, 0.70),
        (-0.24, -0.14),
    )
    light_jitter: float = 0.15
    colour_jitter: float = 0.06
    settle_time: float = 0.6
    max_steps: int = 1500
    terminate_on_success: bool = True
    terminate_on_failure: bool = False
    scene: SceneConfig = field(default_factory=SceneConfig)
    thresholds: SubtaskThresholds = field(default_factory=SubtaskThresholds)

    def __post_init__(self):
        # Plain mappings (from Hydra or JSON) become the nested dataclasses.
        if isinstance(self.scene, dict):
            self.scene = SceneConfig(**self.scene)
        if isinstance(self.thresholds, dict):
            self.thresholds = SubtaskThresholds(**self.thresholds)
        self.image_size = tuple(int(v) for v in self.image_size)
        self.cameras = tuple(self.cameras)
        lo, hi = self.n_grains
        if not 1 <= lo <= hi <= self.scene.n_grains_max:
            raise ValueError(
                f"PouringEnvConfig.n_grains: expected 1 <= lo <= hi <= "
                f"scene.n_grains_max={self.scene.n_grains_max}, found {self.n_grains}"
            )
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown:
            raise ValueError(f"PouringEnvConfig.cameras: expected a subset of {CAMERAS}, "
                             f"found {sorted(unknown)}")


class PouringEnv:
    """The dual-arm pouring task; see the module docstring for spaces and semantics."""

    def __init__(self, config: PouringEnvConfig | None = None, **overrides):
        cfg = config or PouringEnvConfig()
        if overrides:
            cfg = PouringEnvConfig(**{**cfg.__dict__, **overrides})
        self.config = cfg
        self.model = build_model(cfg.scene)
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.n_substeps = max(1, round(1.0 / (cfg.control_hz * self.dt)))
        self.control_dt = self.n_substeps * self.dt
        self._index_model()
        self.ik = {arm: ArmIK(self.model, f"{arm}/") for arm in ARMS}
        self.home_q = self._compute_home()
        self._renderer: mujoco.Renderer | None = None
        self._defaults = {
            "light_diffuse": self.model.light_diffuse.copy(),
            "light_pos": self.model.light_pos.copy(),
            "mat_rgba": self.model.mat_rgba.copy(),
            "geom_rgba": self.model.geom_rgba.copy(),
        }
        self.tracker = SubtaskTracker(cfg.thresholds)
        self.rng = np.random.default_rng()
        self.phase = -1
        self.n_active = 0
        self.reset(seed=0)

    # -- model indexing -------------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.model
        joints = [f"{arm}/A{i}" for arm in ARMS for i in range(1, schema.JOINTS_PER_ARM + 1)]
        jid = [m.joint(name).id for name in joints]
        self.arm_qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self.arm_dof = np.array([m.jnt_dofadr[j] for j in jid])
        self.arm_act = np.array([m.actuator(name).id for name in joints])
        self.grip_act = np.array([m.actuator(f"{arm}/gripper").id for arm in ARMS])

        def qadr(joint: str) -> int:
            return int(m.jnt_qposadr[m.joint(joint).id])

        self.finger_qpos = np.array([qadr(f"{arm}/finger_left") for arm in ARMS])
        self.finger_qpos_all = np.array(
            [qadr(f"{arm}/finger_{side}") for arm in ARMS for side in ("left", "right")]
        )
        self.tcp_site = np.array([m.site(f"{arm}/tcp").id for arm in ARMS])
        n = self.config.scene.n_grains_max
        self.grain_body = np.array([m.body(f"grain{i}").id for i in range(n)])
        self.grain_geom = np.array([m.geom(f"grain{i}").id for i in range(n)])
        self.grain_qpos = np.array([m.jnt_qposadr[m.joint(f"grain{i}_free").id] for i in range(n)])
        self.grain_dof = np.array([m.jnt_dofadr[m.joint(f"grain{i}_free").id] for i in range(n)])
        self.body = {name: m.body(name).id for name in ("source", "target")}
        self.obj_qpos = {k: m.jnt_qposadr[m.joint(f"{k}_free").id] for k in self.body}
        self.obj_dof = {k: m.jnt_dofadr[m.joint(f"{k}_free").id] for k in self.body}
        self.table_geom = m.geom("table").id
        self.table_mat = m.material("table_mat").id
        geom_body = m.geom_bodyid
        self.container_geoms = {k: np.flatnonzero(geom_body == b) for k, b in self.body.items()}
        self.finger_bodies = {
            arm: (m.body(f"{arm}/finger_left").id, m.body(f"{arm}/finger_right").id) for arm in ARMS
        }
        self.cam_ids = {name: m.camera(name).id for name in CAMERAS}

    def _compute_home(self) -> np.ndarray:
        rot = grasp_rotation(0.0, HOME_PITCH)
        q_right, err = self.ik["right"].solve(HOME_TCP, rot, _IK_SEED_RIGHT, _IK_SEED_RIGHT,
                                              max_iters=300)
        if err > 1e-3:
            raise RuntimeError(f"home pose unreachable (IK error {err:.4f} m)")
        return np.concatenate([q_right * _MIRROR, q_right])

    # -- reset / randomization -------------------------------------------------------------
    def _place_container(self, name: str, xy, yaw: float) -> None:
        adr = self.obj_qpos[name]
        self.data.qpos[adr : adr + 3] = [xy[0], xy[1], 0.0]
        self.data.qpos[adr + 3 : adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]

    def _grain_lattice(self, centre: np.ndarray, n: int) -> np.ndarray:
        """Close-packed layers of grains inside the source, so they settle with little drop."""
        r = self.config.scene.grain_radius
        spacing = 2.0 * r + 0.0005
        reach = self.config.scene.source.inner_radius - r - 0.0008
        pts = []
        k = 0
        while len(pts) < n:
            shift = (spacing / 2.0, spacing / (2.0 * math.sqrt(3.0))) if k % 2 else (0.0, 0.0)
            z = r + self.config.scene.source.wall + 0.001 + k * spacing * math.sqrt(2.0 / 3.0)
            rows = np.arange(-reach, reach + 1e-9, spacing * math.sqrt(3.0) / 2.0)
            for i, y in enumerate(rows):
                x0 = -reach + (spacing / 2.0 if i % 2 else 0.0)
                for x in np.arange(x0, reach + 1e-9, spacing):
                    px, py = x + shift[0], y + shift[1]
                    if math.hypot(px, py) <= reach:
                        pts.append((px, py, z))
            k += 1
        pts = np.array(pts[:n])
        pts[:, :2] += self.rng.uniform(-0.0003, 0.0003, size=(n, 2))
        return pts + centre

    def _randomize(self) -> None:
        cfg, m, rng = self.config, self.model, self.rng
        (sx, sy), (tx, ty) = cfg.source_region, cfg.target_region
        src_xy = [rng.uniform(*sx), rng.uniform(*sy)]
        tgt_xy = [rng.uniform(*tx), rng.uniform(*ty)]
        wall_step = 2 * math.pi / cfg.scene.source.n_walls
        src_yaw, tgt_yaw = rng.uniform(0, wall_step, size=2)

        self.n_active = int(rng.integers(cfg.n_grains[0], cfg.n_grains[1] + 1))
        self.fill_mass = float(rng.uniform(*cfg.fill_mass))
        grain_mass = self.fill_mass / self.n_active
        friction = float(rng.uniform(*cfg.grain_friction))
        r = cfg.scene.grain_radius
        active = np.arange(len(self.grain_body)) < self.n_active
        m.body_mass[self.grain_body] = grain_mass
        m.body_inertia[self.grain_body] = 0.4 * grain_mass * r * r
        m.body_gravcomp[self.grain_body] = np.where(active, 0.0, 1.0)
        m.geom_contype[self.grain_geom] = active.astype(np.int32)
        m.geom_conaffinity[self.grain_geom] = active.astype(np.int32)
        m.geom_friction[self.grain_geom, 0] = friction
        # The solver's regularisation uses the inverse weights computed from the masses; they
        # must follow the new grain masses or the grains blow up. mj_setConst uses the data as
        # scratch space, so the state is placed afterwards.
        mujoco.mj_setConst(m, self.data)
        mujoco.mj_resetData(m, self.data)

        self._place_container("source", src_xy, src_yaw)
        self._place_container("target", tgt_xy, tgt_yaw)
        centre = np.array([src_xy[0], src_xy[1], 0.0])
        pts = self._grain_lattice(centre, self.n_active)
        for i, adr in enumerate(self.grain_qpos):
            pos = pts[i] if active[i] else [0.0, 0.0, GRAIN_PARK_Z - 0.03 * i]
            self.data.qpos[adr : adr + 3] = pos
            self.data.qpos[adr + 3 : adr + 7] = [1.0, 0.0, 0.0, 0.0]

        d = self._defaults
        scale = 1.0 + rng.uniform(-cfg.light_jitter, cfg.light_jitter, size=(m.nlight, 1))
        m.light_diffuse[:] = np.clip(d["light_diffuse"] * scale, 0.0, 1.0)
        m.light_pos[:] = d["light_pos"] + rng.uniform(-0.2, 0.2, size=d["light_pos"].shape)
        m.mat_rgba[:] = d["mat_rgba"]
        m.mat_rgba[self.table_mat, :3] = np.clip(
            d["mat_rgba"][self.table_mat, :3] + rng.uniform(-1, 1, 3) * cfg.colour_jitter, 0, 1
        )
        m.geom_rgba[:] = d["geom_rgba"]
        for geoms in self.container_geoms.values():
            tint = rng.uniform(-1, 1, 3) * cfg.colour_jitter
            m.geom_rgba[geoms, :3] = np.clip(d["geom_rgba"][geoms, :3] + tint, 0, 1)
        # Parked grains go to geom group 3, which the renderer hides by default.
        m.geom_group[self.grain_geom] = np.where(active, 0, 3)

    def reset(self, seed: int | None = None) -> dict:
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        mujoco.mj_resetData(self.model, self.data)
        self._randomize()
        self.data.qpos[self.arm_qpos] = self.home_q
        self.data.ctrl[self.arm_act] = self.home_q
        self.data.ctrl[self.grip_act] = 0.0
        self.gripper_cmd = np.zeros(2)
        mujoco.mj_forward(self.model, self.data)
        self._torque = self.data.qfrc_actuator[self.arm_dof].copy()
        self._peak_container_force = 0.0
        for _ in range(round(self.config.settle_time / self.dt)):
            self._physics_step()
        self.data.time = 0.0
        self._peak_container_force = 0.0
        self._start_xy = {k: self.container_pose(k)[0][:2] for k in self.body}
        self.step_count = 0
        self.phase = -1
        self.tracker.reset()
        self._prev_tilt = self._source_tilt()
        self._last_state = self._scene_state(tilt_rate=0.0)
        self.tracker.update(self._last_state)
        return self._observe()

    # -- stepping ------------------------------------------------------------------------
    def _physics_step(self) -> None:
        mujoco.mj_step(self.model, self.data)
        # Impacts last a few milliseconds: watch the container contact at every physics step.
        self._peak_container_force = max(self._peak_container_force, self._container_force())
        measured = self.data.qfrc_actuator[self.arm_dof]
        std = self.config.torque_noise_std
        if std > 0:
            measured = measured + self.rng.normal(0.0, std, size=measured.shape)
        fc = self.config.torque_lowpass_hz
        if fc:
            alpha = self.dt / (self.dt + 1.0 / (2.0 * math.pi * fc))
            self._torque += alpha * (measured - self._torque)
        else:
            self._torque = np.array(measured, dtype=float)

    def _joint_targets(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=float)
        if action.shape != (schema.ACTION_DIM,):
            raise ValueError(f"PouringEnv.step: action shape expected ({schema.ACTION_DIM},), "
                             f"found {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("PouringEnv.step: action contains NaN or Inf")
        self.gripper_cmd = np.clip(action[schema.GRIPPERS], 0.0, 1.0)
        self.data.ctrl[self.grip_act] = self.gripper_cmd * FINGER_TRAVEL
        # Targets beyond the joint limits are clipped, as the robot's controller would.
        jr = self.model.jnt_range[self.model.actuator_trnid[self.arm_act, 0]]
        return np.clip(action[: schema.N_ARM_JOINTS], jr[:, 0], jr[:, 1])

    def step(self, action: np.ndarray):
        target = self._joint_targets(action)
        previous = self.data.ctrl[self.arm_act].copy()
        self._peak_container_force = 0.0
        for i in range(1, self.n_substeps + 1):
            ramp = i / self.n_substeps if self.config.interpolate_targets else 1.0
            self.data.ctrl[self.arm_act] = previous + ramp * (target - previous)
            self._physics_step()
        self.step_count += 1
        tilt = self._source_tilt()
        state = self._scene_state(tilt_rate=(tilt - self._prev_tilt) / self.control_dt)
        self._prev_tilt = tilt
        self._last_state = state
        self.tracker.update(state)
        obs = self._observe()
        info = self.info()
        success = info["subtasks"]["success"]
        terminated = (self.config.terminate_on_success and success) or (
            self.config.terminate_on_failure and self.tracker.failed
        )
        truncated = self.step_count >= self.config.max_steps
        reward = state.grains.target / max(1, self.n_active)
        return obs, reward, bool(terminated), bool(truncated), info

    def set_phase(self, phase: int) -> None:
        """Lets a driving expert record its phase in ``info``."""
        self.phase = int(phase)

    # -- state readout -------------------------------------------------------------------
    def container_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World (position of the bottom centre, rotation matrix) of "source" or "target"."""
        b = self.body[name]
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def _source_tilt(self) -> float:
        _, rot = self.container_pose("source")
        return float(math.acos(np.clip(rot[2, 2], -1.0, 1.0)))

    def grain_positions(self) -> np.ndarray:
        return self.data.xpos[self.grain_body[: self.n_active]].copy()

    def grain_counts(self) -> tuple[GrainCounts, np.ndarray]:
        pts = self.grain_positions()
        dofs = self.grain_dof[: self.n_active]
        vel = self.data.qvel[dofs[:, None] + np.arange(3)[None, :]]
        scfg = self.config.scene
        return count_grains(pts, np.linalg.norm(vel, axis=1), self.container_pose("source"),
                            self.container_pose("target"), scfg.source, scfg.target)

    def _container_force(self) -> float:
        """Total normal force between the two containers now [N]."""
        m, d = self.model, self.data
        ncon = d.ncon
        if ncon == 0:
            return 0.0
        bodies = m.geom_bodyid[d.contact.geom[:ncon]]
        src, tgt = self.body["source"], self.body["target"]
        pair = np.flatnonzero(((bodies[:, 0] == src) & (bodies[:, 1] == tgt))
                              | ((bodies[:, 0] == tgt) & (bodies[:, 1] == src)))
        total = 0.0
        force = np.zeros(6)
        for i in pair:
            mujoco.mj_contactForce(m, d, int(i), force)
            total += abs(force[0])
        return total

    def _contacts(self) -> dict:
        """Holding flags from active contacts and the peak container contact force."""
        m, d = self.model, self.data
        ncon = d.ncon
        result = {"left_holds_source": False, "right_holds_target": False,
                  "left_grips_source": False, "right_grips_target": False,
                  "container_force": self._peak_container_force}
        if ncon == 0:
            return result
        geom = d.contact.geom[:ncon]
        bodies = m.geom_bodyid[geom]
        src, tgt = self.body["source"], self.body["target"]
        table = self.table_geom
        on_table = {
            k: bool(np.any(((geom[:, 0] == table) & (bodies[:, 1] == b))
                           | ((geom[:, 1] == table) & (bodies[:, 0] == b))))
            for k, b in (("source", src), ("target", tgt))
        }
        for arm, obj in GRASPED:
            b = self.body[obj]
            touching = [
                bool(np.any(((bodies[:, 0] == f) & (bodies[:, 1] == b))
                            | ((bodies[:, 1] == f) & (bodies[:, 0] == b))))
                for f in self.finger_bodies[arm]
            ]
            result[f"{arm}_grips_{obj}"] = all(touching)
            result[f"{arm}_holds_{obj}"] = all(touching) and not on_table[obj]
        return result

    def _scene_state(self, tilt_rate: float) -> SceneState:
        counts, _ = self.grain_counts()
        contacts = self._contacts()
        src_pos, src_rot = self.container_pose("source")
        tgt_pos, tgt_rot = self.container_pose("target")
        scfg = self.config.scene
        return SceneState(
            time=float(self.data.time),
            grains=counts,
            n_grains=self.n_active,
            right_holds_target=contacts["right_holds_target"],
            left_holds_source=contacts["left_holds_source"],
            gripper_cmd=self.gripper_cmd.copy(),
            finger_travel=self.data.qpos[self.finger_qpos].copy(),
            source_tilt=self._source_tilt(),
            source_tilt_rate=float(tilt_rate),
            source_mouth=src_pos + src_rot[:, 2] * scfg.source.height,
            target_mouth=tgt_pos + tgt_rot[:, 2] * scfg.target.height,
            target_radius=scfg.target.outer_radius,
            container_force=contacts["container_force"],
            arm_q=self.data.qpos[self.arm_qpos].copy(),
            home_q=self.home_q,
            right_grips_target=contacts["right_grips_target"],
            left_grips_source=contacts["left_grips_source"],
        )

    def object_state(self) -> np.ndarray:
        parts = []
        for name in schema.CONTAINERS:
            adr = self.obj_qpos[name]  # a free joint's qpos: [x y z qw qx qy qz]
            parts.append(self.data.qpos[adr : adr + schema.POSE_DIM])
        return np.concatenate(parts).astype(np.float32)

    def tcp_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        s = self.tcp_site[ARMS.index(arm)]
        return self.data.site_xpos[s].copy(), self.data.site_xmat[s].reshape(3, 3).copy()

    def ee_wrench(self) -> np.ndarray:
        """Per-arm wrench on the TCP from the torque residual (base frame, [F, T])."""
        m, d = self.model, self.data
        residual = self._torque - d.qfrc_gravcomp[self.arm_dof]
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        out = []
        for k, arm in enumerate(ARMS):
            mujoco.mj_jacSite(m, d, jacp, jacr, int(self.tcp_site[k]))
            joints = schema.arm_joint_slice(arm)
            dofs = self.arm_dof[joints]
            jac = np.vstack([jacp[:, dofs], jacr[:, dofs]])
            out.append(-np.linalg.pinv(jac.T, rcond=1e-3) @ residual[joints])
        return np.concatenate(out)

    def robot_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self.arm_qpos], self.gripper_cmd]).astype(np.float32)

    def _observe(self) -> dict:
        obs = {name: self.render(name) for name in self.config.cameras}
        obs[schema.ROBOT_STATE] = self.robot_state()
        obs[schema.JOINT_TORQUE] = self._torque.astype(np.float32)
        obs[schema.EE_WRENCH] = self.ee_wrench().astype(np.float32)
        # Ground truth real data lacks: container poses, for low-dimensional policies.
        obs[schema.OBJECT_STATE] = self.object_state()
        obs[schema.TIMESTAMP] = float(self.data.time)
        return obs

    def info(self) -> dict:
        s = self._last_state
        g = s.grains
        return {
            "subtasks": dict(self.tracker.subtasks),
            "failures": dict(self.tracker.failures),
            "failure_mode": self.tracker.failure_mode,
            "success": self.tracker.subtasks["success"],
            "grains": {"source": g.source, "target": g.target, "flight": g.flight,
                       "spilled": g.spilled, "total": self.n_active},
            "object_state": self.object_state(),
            "phase": self.phase,
            "fill_mass": self.fill_mass,
            "holds": {"left": s.left_holds_source, "right": s.right_holds_target},
            "container_force": s.container_force,
            "approach": self.approach_state(),
            "pour_pose": {
                "tilt_deg": math.degrees(s.source_tilt),
                # the source's mouth centre against the target's rim centre [m]
                "mouth_above_rim": float(s.source_mouth[2] - s.target_mouth[2]),
                "mouth_axis_distance": float(np.linalg.norm(s.source_mouth[:2]
                                                            - s.target_mouth[:2])),
            },
        }

    def approach_state(self) -> dict:
        """Per arm, where its TCP is relative to the container it grasps, and how far that
        container has been pushed since the reset: what decides whether a grasp can close.

        ``axis_distance``: horizontal distance from the TCP to the container's axis [m] (the
        open jaw clears the target's wall by 10 mm on each side when centred); ``height``:
        TCP above the container's bottom [m]; ``shift``: horizontal displacement [m].
        """
        out = {}
        for arm, name in GRASPED:
            tcp, _ = self.tcp_pose(arm)
            pos, _ = self.container_pose(name)
            out[arm] = {
                "axis_distance": float(np.linalg.norm(tcp[:2] - pos[:2])),
                "height": float(tcp[2] - pos[2]),
                "shift": float(np.linalg.norm(pos[:2] - self._start_xy[name])),
            }
        return out

    # -- rendering -----------------------------------------------------------------------
    def render(self, camera: str | None = None) -> np.ndarray:
        camera = camera or "camera_0"
        if camera not in self.cam_ids:
            raise ValueError(f"PouringEnv.render: unknown camera {camera!r}, expected one of "
                             f"{sorted(self.cam_ids)}")
        if self._renderer is None:
            _ensure_headless_gl()
            h, w = self.config.image_size
            self._renderer = mujoco.Renderer(self.model, height=h, width=w)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
