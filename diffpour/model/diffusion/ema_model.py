"""Exponential moving average of a model's weights with a warm-up schedule.

The decay after ``n`` optimisation steps (counted from ``update_after_step``) is

    decay = 1 - (1 + n / inv_gamma) ** -power, clamped to [min_value, max_value]

and 0 for the first step (the average starts as a copy of the model). With power 0.75 the
decay reaches ~0.999 after 10k steps and the 0.9999 ceiling after ~215k.

Each ``step(new_model)``: trainable parameters are averaged; frozen parameters and every
buffer (BatchNorm running statistics, normaliser parameters, ...) are copied, since they
are not learned by the optimiser and an average of them has no meaning.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


class EMAModel:
    """Keeps ``model`` (the EMA copy, e.g. a deep copy of the policy) averaged."""

    def __init__(
        self,
        model: nn.Module,
        update_after_step: int = 0,
        inv_gamma: float = 1.0,
        power: float = 0.75,
        min_value: float = 0.0,
        max_value: float = 0.9999,
    ):
        if inv_gamma <= 0:
            raise ValueError(f"EMAModel: inv_gamma must be > 0, found {inv_gamma}")
        if not 0.0 <= min_value <= max_value <= 1.0:
            raise ValueError(
                f"EMAModel: need 0 <= min_value <= max_value <= 1, found {min_value}, {max_value}"
            )
        self.model = model
        self.model.eval()
        self.model.requires_grad_(False)
        self.update_after_step = int(update_after_step)
        self.inv_gamma = float(inv_gamma)
        self.power = float(power)
        self.min_value = float(min_value)
        self.max_value = float(max_value)
        self.optimization_step = 0
        self.decay = 0.0

    def get_decay(self, optimization_step: int) -> float:
        step = max(0, optimization_step - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, new_model: nn.Module) -> None:
        """Fold ``new_model``'s current weights into the average."""
        self.decay = self.get_decay(self.optimization_step)
        ema_params = dict(self.model.named_parameters())
        averaged, sources = [], []
        for name, param in new_model.named_parameters():
            ema_param = ema_params.get(name)
            if ema_param is None:
                raise KeyError(f"EMAModel: parameter '{name}' is missing from the EMA model")
            if param.requires_grad:
                averaged.append(ema_param)
                sources.append(param.detach().to(ema_param.dtype))
            else:
                ema_param.copy_(param)
        if averaged:
            torch._foreach_mul_(averaged, self.decay)
            torch._foreach_add_(averaged, sources, alpha=1.0 - self.decay)
        ema_buffers = dict(self.model.named_buffers())
        for name, buffer in new_model.named_buffers():
            target = ema_buffers.get(name)
            if target is None:
                raise KeyError(f"EMAModel: buffer '{name}' is missing from the EMA model")
            if target.shape == buffer.shape:
                target.copy_(buffer)
            else:  # e.g. a normaliser field refitted with another width
                target.data = buffer.detach().clone()
        self.optimization_step += 1

    def state_dict(self) -> dict[str, Any]:
        """Plain numbers only (the averaged weights are ``self.model.state_dict()``)."""
        return {
            "optimization_step": int(self.optimization_step),
            "decay": float(self.decay),
            "update_after_step": self.update_after_step,
            "inv_gamma": self.inv_gamma,
            "power": self.power,
            "min_value": self.min_value,
            "max_value": self.max_value,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key in ("optimization_step", "decay"):
            if key not in state:
                raise KeyError(f"EMAModel state is missing '{key}'; found {sorted(state)}")
        self.optimization_step = int(_plain(state["optimization_step"]))
        self.decay = float(_plain(state["decay"]))
        for key in ("update_after_step", "inv_gamma", "power", "min_value", "max_value"):
            if key in state:
                cast = int if key == "update_after_step" else float
                setattr(self, key, cast(_plain(state[key])))


def _plain(value: Any) -> Any:
    return value.item() if torch.is_tensor(value) else value
