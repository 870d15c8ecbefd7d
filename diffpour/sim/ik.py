"""Damped least-squares inverse kinematics for one arm of the pouring scene.

Works on a private ``MjData`` so the simulation state is never touched. The secondary task
pulls the arm towards a rest posture in the Jacobian's null space, which keeps the elbow up
and the solutions close to what a teleoperator would do.
"""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) rotating ``current`` onto ``target`` (3x3 matrices)."""
    err_mat = target @ current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, err_mat.reshape(-1))
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class ArmIK:
    """IK for the TCP site of one arm (joint names ``{prefix}A1..A7``)."""

    def __init__(self, model: mujoco.MjModel, prefix: str, site: str = "tcp"):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(f"{prefix}{site}").id
        joint_ids = [model.joint(f"{prefix}A{i}").id for i in range(1, 8)]
        self.qpos_idx = np.array([model.jnt_qposadr[j] for j in joint_ids])
        self.dof_idx = np.array([model.jnt_dofadr[j] for j in joint_ids])
        self.lower = model.jnt_range[joint_ids, 0] + 0.02
        self.upper = model.jnt_range[joint_ids, 1] - 0.02
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation matrix for arm joints ``q``."""
        self.data.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, self.data)
        return (
            self.data.site_xpos[self.site_id].copy(),
            self.data.site_xmat[self.site_id].reshape(3, 3).copy(),
        )

    def solve(
        self,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        q_init: np.ndarray,
        q_rest: np.ndarray | None = None,
        max_iters: int = 60,
        damping: float = 1e-3,
        rest_gain: float = 0.05,
        tol: float = 1e-4,
        rot_weight: float = 0.5,
    ) -> tuple[np.ndarray, float]:
        """Joint angles reaching the pose; returns (q, final position error in metres)."""
        q = np.array(q_init, dtype=float)
        q_rest = q if q_rest is None else np.asarray(q_rest, dtype=float)
        weights = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        pos_err_norm = np.inf
        for _ in range(max_iters):
            pos, rot = self.forward(q)
            err = np.concatenate([target_pos - pos, rotation_error(rot, target_rot)])
            pos_err_norm = float(np.linalg.norm(err[:3]))
            if pos_err_norm < tol and np.linalg.norm(err[3:]) < 10 * tol:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
            jac = np.vstack([self._jacp[:, self.dof_idx], self._jacr[:, self.dof_idx]])
            jac_w = jac * weights[:, None]
            lhs = jac_w @ jac_w.T + damping * np.eye(6)
            jac_pinv = jac_w.T @ np.linalg.solve(lhs, np.eye(6))
            dq = jac_pinv @ (err * weights)
            null = np.eye(7) - jac_pinv @ jac_w
            dq += null @ (rest_gain * (q_rest - q))
            step = np.linalg.norm(dq)
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, self.lower, self.upper)
        return q, pos_err_norm
