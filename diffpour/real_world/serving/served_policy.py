"""The policy as the server runs it: its observation specs, a session's history turned into
policy input, and ``predict_action`` under one lock (one accelerator, one policy).

``policy`` offers ``predict_action(obs, generator=, num_inference_steps=)`` and the attributes
of DiffusionUnetHybridImagePolicy (``n_obs_steps``, ``n_action_steps``, ``horizon``,
``obs_shapes``...); ``shape_meta`` is the one it was built with.

Each prediction also counts, per low-dim key, the values of the newest step beyond the range
the policy's normalizer was fitted on by more than ``obs_range_margin`` (normalized units):
``obs_out_of_range``, what the robot side's watchdog holds position on.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from diffpour.common.config import to_plain
from diffpour.dataset.pouring_image_dataset import frames_to_tensor
from diffpour.dataset.shape_meta import parse_shape_meta
from diffpour.force.gravity import check_torque_representation, torque_observation
from diffpour.real_world.serving.validation import RequestError, obs_format

DEFAULT_CONTROL_HZ = 10.0


@dataclass
class Prediction:
    """One ``predict_action`` of a session's history, on the host."""

    action: np.ndarray  # (n_action_steps, Da) float32
    action_pred: np.ndarray | None  # (horizon, Da), when asked for
    obs_out_of_range: dict[str, int]
    preprocess_ms: float
    inference_ms: float


class ServedPolicy:
    """``policy`` with the settings it is served under; refuses settings that do not fit it."""

    def __init__(
        self,
        policy: torch.nn.Module,
        shape_meta: Mapping,
        control_hz: float | None = None,
        num_inference_steps: int | None = None,
        obs_range_margin: float | None = 1.0,
        torque_representation: str = "raw",
        name: str | None = None,
    ):
        self.torque_representation = check_torque_representation(torque_representation)
        self.policy = policy.eval()
        self.shape_meta = to_plain(shape_meta)
        self.specs, action_shape = parse_shape_meta(self.shape_meta)
        self.action_dim = int(action_shape[0])
        self.n_obs_steps = int(policy.n_obs_steps)
        self.n_action_steps = int(policy.n_action_steps)
        self.control_hz = float(control_hz) if control_hz is not None else DEFAULT_CONTROL_HZ
        self.max_train_steps = int(getattr(policy, "num_train_timesteps", 10**6))
        self.num_inference_steps = None
        if num_inference_steps is not None:
            try:
                self.num_inference_steps = self.check_steps(int(num_inference_steps))
            except RequestError as exc:
                raise ValueError(exc.message) from None
        policy_shapes = getattr(policy, "obs_shapes", None)
        served_shapes = {s.key: s.shape for s in self.specs}
        if policy_shapes is not None and dict(policy_shapes) != served_shapes:
            raise ValueError(
                f"shape_meta observations {served_shapes} differ from the policy's "
                f"{dict(policy_shapes)}"
            )
        self.obs_range_margin = obs_range_margin
        self.name = name or type(policy).__name__
        self.lock = threading.Lock()

    @property
    def device(self) -> torch.device:
        try:
            return next(iter(self.policy.parameters())).device
        except StopIteration:
            return torch.device("cpu")

    def check_steps(self, steps: int) -> int:
        if not 1 <= steps <= self.max_train_steps:
            raise RequestError(
                "bad_request",
                f"num_inference_steps must be in [1, {self.max_train_steps}], found {steps}",
            )
        return steps

    @property
    def default_steps(self) -> int | None:
        """The denoising steps of a request that names none (None: the policy cannot say)."""
        return (
            self.num_inference_steps
            or int(getattr(self.policy, "num_inference_steps", 0))
            or None
        )

    def describe(self) -> dict[str, Any]:
        """The policy's part of the server's description: shapes, steps, rate."""
        policy = self.policy
        return {
            "policy": self.name,
            "shape_meta": self.shape_meta,
            "obs_format": obs_format(self.specs),
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "horizon": int(getattr(policy, "horizon", self.n_action_steps)),
            "n_latency_steps": int(getattr(policy, "n_latency_steps", 0)),
            "action_dim": self.action_dim,
            "control_hz": self.control_hz,
            "num_inference_steps": self.default_steps,
        }

    def predict(
        self,
        history: Mapping[str, np.ndarray],
        generator: torch.Generator | None,
        num_inference_steps: int | None,
        with_action_pred: bool = False,
    ) -> Prediction:
        """The action chunk for a session's stacked history (To, wire shape) per key."""
        start = time.perf_counter()
        batch = self._policy_input(history)
        out_of_range = self._out_of_range(batch)
        with self.lock:
            preprocess_ms = (time.perf_counter() - start) * 1e3
            began = time.perf_counter()
            result = self.policy.predict_action(
                batch, generator=generator, num_inference_steps=num_inference_steps
            )
            action = result["action"][0].float().cpu().numpy()
            inference_ms = (time.perf_counter() - began) * 1e3
        action_pred = None
        if with_action_pred:
            action_pred = result["action_pred"][0].float().cpu().numpy()
        return Prediction(action, action_pred, out_of_range, preprocess_ms, inference_ms)

    def _out_of_range(self, batch: Mapping[str, torch.Tensor]) -> dict[str, int]:
        """Per low-dim key: values of the newest step beyond the normalizer's fitted range
        by more than obs_range_margin (as the policy sees them, torque representation and
        all)."""
        normalizer = getattr(self.policy, "normalizer", None)
        if self.obs_range_margin is None or normalizer is None:
            return {}
        return {
            spec.key: normalizer[spec.key].count_out_of_range(
                batch[spec.key][:, -1], self.obs_range_margin
            )
            for spec in self.specs
            if spec.type == "low_dim" and spec.key in normalizer
        }

    def _policy_input(self, stacked: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """History (To, wire shape) per key -> policy tensors (1, To, *shape_meta shape)."""
        device = self.device
        batch = {}
        for spec in self.specs:
            values = stacked[spec.key]
            if spec.key == "joint_torque" and self.torque_representation != "raw":
                if "robot_state" not in stacked:
                    raise RequestError(
                        "bad_observation",
                        f"torque_representation={self.torque_representation!r} needs "
                        "'robot_state' (joint positions) in every observation",
                    )
                values = torque_observation(
                    stacked["robot_state"], values, self.torque_representation
                ).astype(np.float32)
            if spec.type == "rgb":
                tensor = frames_to_tensor(values, spec.shape[1:])
            else:
                tensor = torch.from_numpy(values)
            batch[spec.key] = tensor.unsqueeze(0).to(device)
        return batch
