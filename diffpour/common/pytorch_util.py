"""Small tensor helpers shared by datasets, policies and workspaces."""

from collections.abc import Callable
from typing import Any

import torch


def dict_apply(x: dict[str, Any], func: Callable[[Any], Any]) -> dict[str, Any]:
    """Apply ``func`` to every leaf of a (possibly nested) dict."""
    return {
        key: dict_apply(value, func) if isinstance(value, dict) else func(value)
        for key, value in x.items()
    }


def to_device(x: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """Move every tensor leaf of a nested dict to ``device`` (non-blocking where possible)."""
    return dict_apply(x, lambda t: t.to(device, non_blocking=True) if torch.is_tensor(t) else t)
