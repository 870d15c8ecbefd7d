"""Held mass from the residual joint torque through the arm Jacobian (no black-box wrench).

A mass m held at a point p (the TCP by default) needs the joint torque J_p(q)^T [0, 0, m g]
on top of the arm's own gravity torque, so with tau_res = tau_raw - tau_grav(q)

    tau_res ~= m * g * J_p(q)[z, :]^T                               (mode "point")

is linear in m and solved by least squares over the joints (and over a window of steps).
When the centre of mass is not at p (a tilted container, grains sliding), the weight also
exerts a moment c x [0, 0, -m g] about p; with theta = [m, m c_x, m c_y] (c horizontal, base
frame)

    tau_res ~= g * (m J_p[z] - m c_x J_r[y] + m c_y J_r[x])^T       (mode "free_com")

is still linear, and the lever arm that defeats the wrench-based estimate (thesis section
5.2) is estimated instead of ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffpour.common.schema import (
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    ROBOT_STATE_DIM,
    arm_joint_slice,
    gripper_column,
)
from diffpour.force.gravity import ArmModel, DualArmModel, default_model

MODES = ("point", "free_com")


@dataclass
class PayloadEstimate:
    """Per-step least-squares payload; NaN where the configuration cannot see the mass."""

    mass: np.ndarray  # (T,) [kg]
    com_offset: np.ndarray | None  # (T, 2) horizontal offset [m] of the COM (free_com only)
    sensitivity: np.ndarray  # (T,) |d tau / d m| [Nm/kg] of the window: how well m is seen
    fit_residual: np.ndarray  # (T,) RMS misfit [Nm] of the window's equations: other forces


def payload_regressor(arm_model: ArmModel, q: np.ndarray, mode: str = "point",
                      offset=None) -> np.ndarray:
    """Regressor A (T, 7, k) with tau_res[t] ~= A[t] @ theta; k = 1 (point) or 3 (free_com)."""
    if mode not in MODES:
        raise ValueError(f"payload mode must be one of {MODES}, found {mode!r}")
    q = np.asarray(q, dtype=np.float64).reshape(-1, JOINTS_PER_ARM)
    g = arm_model.gravity
    columns = 1 if mode == "point" else 3
    regressor = np.empty((len(q), JOINTS_PER_ARM, columns))
    for t in range(len(q)):
        jacp, jacr, _ = arm_model.point_jacobians(q[t], offset)
        regressor[t, :, 0] = g * jacp[2]
        if mode == "free_com":
            regressor[t, :, 1] = -g * jacr[1]
            regressor[t, :, 2] = g * jacr[0]
    return regressor


def estimate_payload(residual: np.ndarray, q: np.ndarray, arm_model: ArmModel | None = None,
                     mode: str = "point", offset=None, window: int = 1, joints=None,
                     min_sensitivity: float = 0.5, trailing: bool = False) -> PayloadEstimate:
    """Least-squares held mass per step from one arm's residual torque (T, 7).

    ``window`` steps centred on each step (``trailing``: the step and the ones before it, so
    that no step uses later ones) are solved together (averages noise; in ``free_com`` mode
    the COM offset is taken in the base frame, so keep the window short against the arm's
    rotation); ``joints`` (1-based) restricts the equations to some joints; steps whose mass
    sensitivity ||d tau / d m|| is below ``min_sensitivity`` [Nm/kg] give NaN instead of a
    guess. The fit's RMS misfit tells a held mass (small) from other forces, such as the
    containers pressing on each other (large).
    """
    residual = np.asarray(residual, dtype=np.float64).reshape(-1, JOINTS_PER_ARM)
    q = np.asarray(q, dtype=np.float64).reshape(-1, JOINTS_PER_ARM)
    if len(residual) != len(q):
        raise ValueError(f"residual has {len(residual)} steps, q has {len(q)}")
    arm_model = arm_model or default_model().arms["left"]
    regressor = payload_regressor(arm_model, q, mode, offset)
    if joints is not None:
        rows = [int(j) - 1 for j in joints]
        if any(not 0 <= r < JOINTS_PER_ARM for r in rows):
            raise ValueError(f"joints must be 1-based in 1..{JOINTS_PER_ARM}, found {list(joints)}")
        regressor, residual = regressor[:, rows], residual[:, rows]
    # normal equations per step, summed over the window with cumulative sums
    normal = np.einsum("tjk,tjl->tkl", regressor, regressor)
    rhs = np.einsum("tjk,tj->tk", regressor, residual)
    normal_w = _window_sum(normal, window, trailing)
    rhs_w = _window_sum(rhs, window, trailing)
    square_w = _window_sum(np.einsum("tj,tj->t", residual, residual), window, trailing)
    count = _window_sum(np.ones(len(q)), window, trailing)
    sensitivity = np.sqrt(normal_w[:, 0, 0] / count)
    theta = np.full(rhs_w.shape, np.nan)
    ok = sensitivity >= min_sensitivity
    if mode == "free_com":
        ok &= np.linalg.cond(normal_w) < 1e8
    if np.any(ok):
        theta[ok] = np.linalg.solve(normal_w[ok], rhs_w[ok][..., None])[..., 0]
    mass = theta[:, 0]
    com = None
    if mode == "free_com":
        with np.errstate(divide="ignore", invalid="ignore"):
            com = theta[:, 1:3] / mass[:, None]
    # |A theta - b|^2 summed over the window, from the normal equations
    misfit = (np.einsum("tk,tkl,tl->t", theta, normal_w, theta)
              - 2.0 * np.einsum("tk,tk->t", theta, rhs_w) + square_w)
    rows = count * regressor.shape[1]
    fit_residual = np.sqrt(np.clip(misfit, 0.0, None) / rows)
    return PayloadEstimate(mass, com, sensitivity, fit_residual)


def _window_sum(x: np.ndarray, window: int, trailing: bool = False) -> np.ndarray:
    """Sum of ``window`` steps centred on each step, or ending at it (``trailing``);
    shorter at the ends."""
    window = max(int(window), 1)
    if window == 1:
        return x.copy()
    csum = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    half = window - 1 if trailing else window // 2
    idx = np.arange(len(x))
    lo = np.clip(idx - half, 0, len(x))
    hi = np.clip(idx - half + window, 0, len(x))
    return csum[hi] - csum[lo]


def estimate_held_mass(robot_state: np.ndarray, joint_torque: np.ndarray, arm: str = "left",
                       model: DualArmModel | None = None, timestamps: np.ndarray | None = None,
                       unloaded: np.ndarray | None = None, **kwargs) -> PayloadEstimate:
    """Payload of one arm straight from dataset arrays: robot_state (T, 16), joint_torque
    (T, 14). ``model``: the arms with their tools (default the simulator's grippers;
    ``gravity.tool_model(tools)`` for a lab's), whose TCP is the default mass point. With
    ``timestamps`` and an ``unloaded`` mask (steps where the arm holds nothing, e.g. before the
    grasp) a speed-proportional torque is fitted there and removed first
    (:func:`fit_velocity_torque`). Other keyword arguments go to :func:`estimate_payload`."""
    model = model or default_model()
    state = np.asarray(robot_state, dtype=np.float64)
    torque = np.asarray(joint_torque, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] != ROBOT_STATE_DIM or (
        torque.shape != (len(state), N_ARM_JOINTS)
    ):
        raise ValueError(f"robot_state must be (T, {ROBOT_STATE_DIM}) and joint_torque "
                         f"(T, {N_ARM_JOINTS}), found {state.shape} and {torque.shape}")
    arm_model = model.arms[arm]
    q = state[:, arm_joint_slice(arm)]
    tau_grav = arm_model.gravity_torque(q, state[:, gripper_column(arm)])
    residual = torque[:, arm_joint_slice(arm)] - tau_grav
    if unloaded is not None:
        if timestamps is None:
            raise ValueError("estimate_held_mass: the velocity fit (unloaded=...) needs "
                             "timestamps")
        qd = np.gradient(q, np.asarray(timestamps, dtype=np.float64), axis=0)
        residual = residual - fit_velocity_torque(residual, qd, unloaded) * qd
    return estimate_payload(residual, q, arm_model, **kwargs)


def fit_velocity_torque(residual: np.ndarray, qd: np.ndarray, unloaded: np.ndarray) -> np.ndarray:
    """Per-joint coefficient b [Nm s/rad] of the torque that follows joint speed (viscous
    friction, or a servo's tracking lag), fitted by least squares on ``unloaded`` steps where
    the arm holds nothing (e.g. before the grasp): residual_j ~= b_j * qd_j there.
    Subtract ``b * qd`` from the residual before :func:`estimate_payload`."""
    residual = np.asarray(residual, dtype=np.float64).reshape(-1, JOINTS_PER_ARM)
    qd = np.asarray(qd, dtype=np.float64).reshape(-1, JOINTS_PER_ARM)
    unloaded = np.asarray(unloaded, dtype=bool).reshape(-1)
    if not len(residual) == len(qd) == len(unloaded):
        raise ValueError(f"residual, qd and unloaded must have the same length, found "
                         f"{len(residual)}, {len(qd)}, {len(unloaded)}")
    r, v = residual[unloaded], qd[unloaded]
    energy = np.einsum("tj,tj->j", v, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(energy > 1e-9, np.einsum("tj,tj->j", v, r) / energy, 0.0)
    return b
