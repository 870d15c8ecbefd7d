"""Mixed-precision training: ``training.mixed_precision`` -> an autocast context.

``bf16`` runs the forward pass (and the loss) under ``torch.autocast(<device type>,
torch.bfloat16)``: matmuls and convolutions compute in bfloat16 (AMX/AVX-512 on a CPU,
tensor cores on a GPU) while parameters, gradients, optimizer state and EMA stay float32.
bfloat16 has float32's exponent range, so no gradient scaling is needed.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch

KEY = "training.mixed_precision"
DTYPES: dict[str, torch.dtype | None] = {"no": None, "bf16": torch.bfloat16}


def check_mixed_precision(value: Any, key: str = KEY) -> str:
    """The validated mode name; YAML's unquoted ``no`` (parsed as ``False``) means ``"no"``."""
    if value is False:
        value = "no"
    if not isinstance(value, str) or value not in DTYPES:
        raise ValueError(f"{key} must be one of {sorted(DTYPES)}, found {value!r}")
    return value


def autocast(mode: str, device: torch.device | str) -> contextlib.AbstractContextManager:
    """``torch.autocast`` for ``mode`` on ``device``'s type, or a no-op for ``"no"``."""
    dtype = DTYPES[check_mixed_precision(mode)]
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)
