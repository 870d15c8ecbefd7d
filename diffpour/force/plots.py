"""Figures of the torque analysis (thesis Figures 5.1 and 5.2, rho, raw vs residual).

Each function draws into a new matplotlib figure and returns it; the caller shows or saves it
(the CLI selects the Agg backend, notebooks use their inline one).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from diffpour.common.schema import ARMS, JOINTS_PER_ARM, arm_joint_slice, joint_column
from diffpour.force.segmentation import EpisodeSegmentation, KeyEvents

EVENT_COLOURS = ("tab:green", "tab:orange", "tab:red", "tab:purple", "tab:brown")


def plot_joint_torques(timestamps: np.ndarray, joint_torque: np.ndarray, title: str = ""):
    """All 14 joint torques over time, one panel per arm (Figure 5.1)."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, arm in zip(axes, ARMS, strict=True):
        torque = joint_torque[:, arm_joint_slice(arm)]
        for j in range(torque.shape[1]):
            ax.plot(timestamps, torque[:, j], lw=1.0, label=f"joint {j + 1}")
        ax.set_ylabel(f"{arm} arm torque [Nm]")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=JOINTS_PER_ARM, fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "Joint torques over time")
    fig.tight_layout()
    return fig


def _mark_events(ax, events: KeyEvents, style: str = "-", label_prefix: str = "") -> None:
    for k, name in enumerate(events.names):
        if events.indices[k] < 0:
            continue
        ax.axvline(events.times[k], color=EVENT_COLOURS[k % len(EVENT_COLOURS)], ls=style,
                   lw=1.5, label=f"{label_prefix}{name.replace('_', ' ')}")


def plot_key_events(segmentation: EpisodeSegmentation, joint_torque: np.ndarray, arm: str,
                    joint: int, truth: KeyEvents | None = None,
                    phase: np.ndarray | None = None, title: str = ""):
    """One joint's torque with the detected events (solid) against the ground truth (dashed)
    and the ground-truth phases as background bands (Figure 5.2)."""
    t = segmentation.timestamps
    raw = joint_torque[:, joint_column(arm, joint)]
    fig, ax = plt.subplots(figsize=(10, 4))
    if phase is not None:
        _shade_phases(ax, t, np.asarray(phase))
    ax.plot(t, raw, color="0.6", lw=0.8, label="raw")
    signal = segmentation.signal
    if segmentation.method == "progress":  # the poured fraction, on its own axis
        twin = ax.twinx()
        twin.plot(t, signal, color="tab:green", lw=1.5)
        twin.set_ylabel("poured fraction (torque estimate)", color="tab:green")
        twin.set_ylim(-0.05, 1.05)
    elif signal.ndim == 1:
        ax.plot(t, signal, color="tab:blue", lw=1.5, label="smoothed")
    found = segmentation.events.indices[segmentation.events.indices >= 0]
    ax.plot(t[found], raw[found], "kv", ms=8, label="detected events")
    _mark_events(ax, segmentation.events, "-")
    if truth is not None:
        _mark_events(ax, truth, "--", "true ")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"{arm} joint {joint} torque [Nm]")
    ax.set_title(title or f"{arm} arm joint {joint}: key events ({segmentation.method})")
    ax.legend(fontsize=7, ncol=3, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _shade_phases(ax, t: np.ndarray, phase: np.ndarray) -> None:
    changes = np.flatnonzero(np.diff(phase)) + 1
    bounds = np.concatenate([[0], changes, [len(phase)]])
    cmap = plt.get_cmap("tab20")
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        ax.axvspan(t[start], t[min(stop, len(t) - 1)], color=cmap(int(phase[start]) % 20),
                   alpha=0.15, lw=0)
        ax.text(t[start], 1.0, str(int(phase[start])), transform=ax.get_xaxis_transform(),
                fontsize=7, va="bottom")


def plot_pouring_ratio(timestamps: np.ndarray, rho: np.ndarray, rho_minimum: float,
                       true_rho: np.ndarray | None = None, complete_index: int = -1):
    """rho over time with rho = 1 and rho_min, and the completion signal."""
    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.plot(timestamps, rho, label="rho from the estimated wrench")
    if true_rho is not None:
        ax.plot(timestamps, true_rho, "k--", lw=1, label="rho from the true held mass")
    ax.axhline(1.0, color="tab:green", ls=":", label="rho = 1 (grasped, full)")
    ax.axhline(rho_minimum, color="tab:red", ls=":", label=f"rho_min = {rho_minimum:.2f}")
    if complete_index >= 0:
        ax.axvline(timestamps[complete_index], color="tab:red", label="completion signal")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("rho")
    ax.set_ylim(-0.2, 1.6)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_raw_vs_residual(timestamps: np.ndarray, raw: np.ndarray, residual: np.ndarray,
                         arm: str = "left"):
    """The arm's raw torque next to the residual after its own gravity torque."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharex=True)
    cols = arm_joint_slice(arm)
    for ax, values, name in ((axes[0], raw, "raw"), (axes[1], residual, "residual")):
        for j, column in enumerate(range(cols.start, cols.stop)):
            ax.plot(timestamps, values[:, column], lw=1.0, label=f"joint {j + 1}")
        ax.set_title(f"{arm} arm, {name} torque")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("torque [Nm]")
    axes[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig
