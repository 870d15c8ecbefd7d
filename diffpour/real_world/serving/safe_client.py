"""The robot side of a served policy with its safety layer: action filter and watchdog.

    client = PolicyClient("workstation", 5555, secret=os.environ["DIFFPOUR_POLICY_SECRET"])
    robot = SafePolicyClient(client)          # filter settings: conf/safety/iiwa7.yaml
    robot.start(robot_state)                  # an episode begins where the arms are
    while running:
        robot.act(obs)                        # the next chunk, or a hold (and why)
        for _ in range(n_action_steps):
            command = robot.command()         # the target of this control period
            send_to_arms(command.target)      # ... then wait for the next period

Watchdog: the arms hold their last safe target, and the reason is counted, when the server
does not answer within ``deadline_s`` (default: one chunk's duration), cannot be reached,
refuses the observation, or reports more than ``max_torque_out_of_range`` torque values
beyond the range its normalizer was fitted on (``obs_out_of_range``; the server's
``obs_range_margin`` says how far beyond). Step k of a chunk is due in the control period that
starts at obs_time + (n_latency_steps + k) / control_hz and is never sent after that period:
:meth:`SafePolicyClient.command` skips steps whose time has passed and holds after the last.
Every target is filtered by :class:`~diffpour.safety.action_safety.ActionSafetyFilter`
when it is sent, against the last target actually sent. :meth:`SafePolicyClient.report`
gives both counts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from diffpour.real_world.serving.policy_client import (
    PolicyClient,
    PolicyConnectionError,
    PolicyServerError,
    PolicyTimeoutError,
)
from diffpour.safety.action_safety import ActionSafetyConfig, ActionSafetyFilter

HOLD_REASONS = (
    "server_timeout",
    "server_unreachable",
    "server_error",
    "torque_out_of_range",
    "chunk_expired",
    "safety_stop",
)
TORQUE_KEY = "joint_torque"


@dataclass(frozen=True)
class Command:
    """The target to send now; ``held``: the last safe one again, ``reasons`` say why (or
    which checks of the filter changed the target)."""

    target: np.ndarray
    held: bool
    reasons: tuple[str, ...] = ()


class SafePolicyClient:
    def __init__(
        self,
        client: PolicyClient,
        safety: ActionSafetyConfig | Mapping | None = None,
        deadline_s: float | None = None,
        max_torque_out_of_range: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.client = client
        self.filter = ActionSafetyFilter(safety)
        self.period = 1.0 / self.filter.config.control_hz
        self.deadline_s = deadline_s
        self.max_torque_out_of_range = int(max_torque_out_of_range)
        self.clock = clock
        self._chunk: np.ndarray | None = None
        self._chunk_start = 0.0
        self._next_step = 0
        self._hold_reason = "chunk_expired"  # before the first chunk there is nothing to run
        self.holds = dict.fromkeys(HOLD_REASONS, 0)
        self.last_hold: str | None = None
        self.chunks = 0
        self.held_steps = 0
        self.skipped_steps = 0

    def start(self, robot_state: Any) -> None:
        """Start an episode: check the served policy's rate, clear its history, and filter
        from the arms' current targets (robot_state: joints + gripper commands). Raises
        when the server cannot be reached: the arms have not moved yet."""
        # The step limits are per control period: the policy must run at the robot's rate.
        self.client.check_compatible(control_hz=self.filter.config.control_hz)
        self.client.reset()
        self.filter.reset(robot_state)
        self._chunk = None
        self._hold_reason = "chunk_expired"

    def act(self, obs: Mapping[str, Any], obs_time: float | None = None) -> str | None:
        """Ask for the chunk of observation ``obs``, taken at ``obs_time`` (the clock's
        seconds; default: now). Returns None when a chunk came, else why the arms hold."""
        obs_time = self.clock() if obs_time is None else float(obs_time)
        self._chunk = None
        try:
            info = self.client.server_info or self.client.hello()
            chunk_s = int(info["n_action_steps"]) * self.period
            deadline = self.deadline_s if self.deadline_s is not None else chunk_s
            actions, reply = self.client.act(obs, timeout=deadline)
        except PolicyTimeoutError as exc:
            return self._hold("server_timeout", exc)
        except PolicyConnectionError as exc:
            return self._hold("server_unreachable", exc)
        except PolicyServerError as exc:
            return self._hold("server_error", exc)
        beyond = int(reply.get("obs_out_of_range", {}).get(TORQUE_KEY, 0))
        if beyond > self.max_torque_out_of_range:
            return self._hold(
                "torque_out_of_range",
                f"{beyond} joint_torque value(s) beyond the training range by more than "
                f"obs_range_margin={info.get('obs_range_margin')} (allowed: "
                f"{self.max_torque_out_of_range})",
            )
        self._chunk = np.asarray(actions, dtype=np.float64)
        self._chunk_start = obs_time + int(info.get("n_latency_steps", 0)) * self.period
        self._next_step = 0
        self.chunks += 1
        return None

    def command(self, now: float | None = None) -> Command:
        """The target for the control period at ``now`` (the clock's seconds; default: now)."""
        now = self.clock() if now is None else float(now)
        if self._chunk is not None:
            due = math.floor((now - self._chunk_start) / self.period)
            if due >= len(self._chunk):
                self.skipped_steps += len(self._chunk) - self._next_step
                late = due - len(self._chunk) + 1
                self._hold("chunk_expired", f"past the chunk's last step by {late} period(s)")
            elif due < self._next_step:  # not due yet, or this period's step was sent already
                return Command(self.filter.last_target, held=due < 0)
            else:
                self.skipped_steps += due - self._next_step
                self._next_step = due + 1
                result = self.filter.step(self._chunk[due])
                if result.stopped:
                    self._hold("safety_stop", ", ".join(result.reasons))
                return Command(result.target, result.stopped, result.reasons)
        self.held_steps += 1
        return Command(self.filter.last_target, held=True, reasons=(self._hold_reason,))

    def _hold(self, reason: str, detail: Any) -> str:
        self._chunk = None
        self._hold_reason = reason
        self.holds[reason] += 1
        self.last_hold = f"{reason}: {detail}"
        return reason

    def report(self) -> dict[str, Any]:
        """What the filter changed and when (and why) the watchdog held position."""
        return {
            "safety": self.filter.report(),
            "watchdog": {
                "chunks": self.chunks,
                "held_steps": self.held_steps,
                "skipped_steps": self.skipped_steps,
                "holds": dict(self.holds),
                "last_hold": self.last_hold,
            },
        }
