"""Per-key affine normalizers whose parameters travel inside a policy's state dict.

``LinearNormalizer`` holds one ``SingleFieldLinearNormalizer`` per observation/action key.
Every field stores its affine map (``scale``, ``offset``), the statistics it was fitted on
and optional clip bounds as module buffers, so ``policy.state_dict()`` carries them and a
fresh ``LinearNormalizer().load_state_dict(sd)`` rebuilds the fields on demand.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

DEFAULT_KEY = "_default"
_FIELD_BUFFERS = (
    "scale",
    "offset",
    "input_min",
    "input_max",
    "input_mean",
    "input_std",
    "clip_min",
    "clip_max",
)


def _as_tensor(x: Any) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    return torch.as_tensor(np.asarray(x))


class SingleFieldLinearNormalizer(nn.Module):
    """``y = x * scale + offset`` over the last dimension (``scale`` broadcasts)."""

    def __init__(self, dim: int = 1):
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("input_min", torch.zeros(dim))
        self.register_buffer("input_max", torch.zeros(dim))
        self.register_buffer("input_mean", torch.zeros(dim))
        self.register_buffer("input_std", torch.ones(dim))
        # Clip bounds in normalized space; +-inf means "no clipping".
        self.register_buffer("clip_min", torch.tensor(float("-inf")))
        self.register_buffer("clip_max", torch.tensor(float("inf")))
        # How many normalized values were clipped since creation / reset (not saved).
        self.register_buffer("n_clipped", torch.zeros((), dtype=torch.int64), persistent=False)
        # Host-side copy of "are clip bounds set", so normalize never syncs a GPU to check.
        self._clipping = False

    # ------------------------------------------------------------------ construction
    @classmethod
    def create_fit(cls, data: Any, **kwargs) -> SingleFieldLinearNormalizer:
        field = cls()
        field.fit(data, **kwargs)
        return field

    @classmethod
    def create_identity(cls, dim: int = 1) -> SingleFieldLinearNormalizer:
        """Identity map (used for RGB keys: images stay in [0, 1])."""
        return cls(dim)

    @classmethod
    def create_manual(
        cls, scale: Any, offset: Any, input_stats: Mapping[str, Any] | None = None
    ) -> SingleFieldLinearNormalizer:
        scale_t = _as_tensor(scale).float().reshape(-1)
        field = cls(scale_t.numel())
        field.scale.copy_(scale_t)
        field.offset.copy_(_as_tensor(offset).float().reshape(-1))
        for name, value in (input_stats or {}).items():
            getattr(field, f"input_{name}").copy_(_as_tensor(value).float().reshape(-1))
        return field

    def fit(
        self,
        data: Any,
        mode: str = "limits",
        output_max: float = 1.0,
        output_min: float = -1.0,
        range_eps: float = 1e-4,
        clip_margin: float | None = None,
    ) -> SingleFieldLinearNormalizer:
        """Fit on ``data`` (..., D); statistics are taken over every leading dimension.

        ``limits`` maps [min, max] to [output_min, output_max]; ``gaussian`` maps to zero
        mean, unit std. A dimension whose range (or std) is below ``range_eps`` gets scale 1
        and is centred instead of divided by ~0. ``clip_margin`` (in normalized units)
        clips normalized inputs to [output_min - margin, output_max + margin].
        """
        if mode not in ("limits", "gaussian"):
            raise ValueError(f"normalizer mode must be 'limits' or 'gaussian', found {mode!r}")
        x = _as_tensor(data).detach().to(torch.float64)
        if x.ndim == 0:
            x = x.reshape(1, 1)
        x = x.reshape(-1, x.shape[-1])
        if x.shape[0] == 0:
            raise ValueError("cannot fit a normalizer on an empty array")
        if not torch.isfinite(x).all():
            raise ValueError("cannot fit a normalizer on data containing NaN or Inf")
        x_min, x_max = x.min(dim=0).values, x.max(dim=0).values
        x_mean, x_std = x.mean(dim=0), x.std(dim=0, unbiased=False)
        if mode == "limits":
            x_range = x_max - x_min
            flat = x_range < range_eps
            scale = (output_max - output_min) / torch.where(flat, torch.ones_like(x_range), x_range)
            offset = output_min - scale * x_min
            # Constant dimensions map to the middle of the output range.
            centre = (output_max + output_min) / 2.0
            scale = torch.where(flat, torch.ones_like(scale), scale)
            offset = torch.where(flat, centre - x_min, offset)
        else:
            flat = x_std < range_eps
            scale = 1.0 / torch.where(flat, torch.ones_like(x_std), x_std)
            offset = -x_mean * scale
        self._set_buffers(
            scale=scale,
            offset=offset,
            input_min=x_min,
            input_max=x_max,
            input_mean=x_mean,
            input_std=x_std,
        )
        if clip_margin is not None:
            if clip_margin < 0:
                raise ValueError(f"clip_margin must be >= 0, found {clip_margin}")
            self.clip_min = torch.tensor(output_min - clip_margin, device=self.scale.device)
            self.clip_max = torch.tensor(output_max + clip_margin, device=self.scale.device)
        self._clipping = clip_margin is not None
        return self

    def _set_buffers(self, **values: torch.Tensor) -> None:
        device = self.scale.device
        for name, value in values.items():
            setattr(self, name, value.to(device=device, dtype=torch.float32).contiguous())

    # ------------------------------------------------------------------ mapping
    def _params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return self.scale.to(x.device, dtype), self.offset.to(x.device, dtype)

    def normalize(self, x: Any) -> torch.Tensor:
        """``x * scale + offset`` (then clipped, if fitted with a margin).

        uint8 input is read as camera bytes and mapped to [0, 1] first, on its device, so
        a loader may ship frames as uint8 (4x less to move) and an identity field still
        yields the float images in [0, 1] the encoders expect.
        """
        x = _as_tensor(x)
        if x.dtype == torch.uint8:
            x = x.to(torch.float32).mul_(1.0 / 255.0)
        scale, offset = self._params(x)
        y = x * scale + offset
        if self._clipping:
            lo, hi = self.clip_min.to(y.device, y.dtype), self.clip_max.to(y.device, y.dtype)
            # Accumulate on-device: no host sync per batch.
            self.n_clipped += ((y < lo) | (y > hi)).sum().to(self.n_clipped.device)
            y = torch.clamp(y, lo, hi)
        return y

    def unnormalize(self, y: Any) -> torch.Tensor:
        y = _as_tensor(y)
        scale, offset = self._params(y)
        return (y - offset) / scale

    def forward(self, x: Any) -> torch.Tensor:
        return self.normalize(x)

    def reset_clip_count(self) -> None:
        self.n_clipped.zero_()

    def get_input_stats(self) -> dict[str, torch.Tensor]:
        return {
            "min": self.input_min,
            "max": self.input_max,
            "mean": self.input_mean,
            "std": self.input_std,
        }

    def get_output_stats(self) -> dict[str, torch.Tensor]:
        stats = self.get_input_stats()
        return {
            "min": self.normalize_no_clip(stats["min"]),
            "max": self.normalize_no_clip(stats["max"]),
            "mean": self.normalize_no_clip(stats["mean"]),
            "std": stats["std"] * self.scale.abs(),
        }

    def normalize_no_clip(self, x: Any) -> torch.Tensor:
        x = _as_tensor(x)
        scale, offset = self._params(x)
        return x * scale + offset

    def count_out_of_range(self, x: Any, margin: float) -> int:
        """How many values of ``x`` lie beyond the fitted data's range by more than ``margin``
        (normalized units): in ``limits`` mode, what ``clip_margin=margin`` would clip.

        One host sync per call: meant for a server's per-request check, not a training loop.
        """
        y = self.normalize_no_clip(x)
        ends = self.normalize_no_clip(self.input_min), self.normalize_no_clip(self.input_max)
        low = torch.minimum(*ends).to(y.device) - margin
        high = torch.maximum(*ends).to(y.device) + margin
        return int(((y < low) | (y > high)).sum())

    # ------------------------------------------------------------------ state dict
    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs
    ):
        # Fields are sized by the data they were fitted on: adopt the saved shapes.
        for name in _FIELD_BUFFERS:
            key = prefix + name
            if key in state_dict:
                current = getattr(self, name)
                if current.shape != state_dict[key].shape:
                    setattr(self, name, torch.empty_like(state_dict[key], device=current.device))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs
        )
        self._clipping = bool(torch.isfinite(self.clip_min) | torch.isfinite(self.clip_max))


class LinearNormalizer(nn.Module):
    """A dict of ``SingleFieldLinearNormalizer`` keyed by observation / action name.

    ``normalize``/``unnormalize`` take a dict (every key must have a field) or a single
    tensor (uses the field fitted from a non-dict ``fit``).
    """

    def __init__(self):
        super().__init__()
        self.fields = nn.ModuleDict()
        # Tells the device of this module when fields are created during load_state_dict.
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)

    def fit(
        self,
        data: Mapping[str, Any] | Any,
        mode: str = "limits",
        output_max: float = 1.0,
        output_min: float = -1.0,
        range_eps: float = 1e-4,
        clip_margin: float | Mapping[str, float] | None = None,
    ) -> LinearNormalizer:
        """Fit one field per key of ``data`` (or a single default field for an array).

        ``clip_margin`` may be a number (every key) or a mapping key -> margin.
        """
        items = data.items() if isinstance(data, Mapping) else [(DEFAULT_KEY, data)]
        for key, value in items:
            margin = clip_margin.get(key) if isinstance(clip_margin, Mapping) else clip_margin
            field = SingleFieldLinearNormalizer().to(self._device_anchor.device)
            field.fit(
                value,
                mode=mode,
                output_max=output_max,
                output_min=output_min,
                range_eps=range_eps,
                clip_margin=margin,
            )
            self.fields[key] = field
        return self

    # ------------------------------------------------------------------ access
    def __getitem__(self, key: str) -> SingleFieldLinearNormalizer:
        if key not in self.fields:
            raise KeyError(f"normalizer has no field {key!r}; fields: {sorted(self.fields)}")
        return self.fields[key]

    def __setitem__(self, key: str, value: SingleFieldLinearNormalizer) -> None:
        if not isinstance(value, SingleFieldLinearNormalizer):
            raise TypeError(
                f"normalizer[{key!r}] must be a SingleFieldLinearNormalizer, "
                f"found {type(value).__name__}"
            )
        self.fields[key] = value.to(self._device_anchor.device)

    def __contains__(self, key: object) -> bool:
        return key in self.fields

    def keys(self):
        return self.fields.keys()

    def update(self, other: LinearNormalizer) -> None:
        for key in other.keys():
            self[key] = other[key]

    # ------------------------------------------------------------------ mapping
    def _apply_fields(self, x: Any, forward: bool) -> Any:
        if isinstance(x, Mapping):
            return {key: self._apply_field(key, value, forward) for key, value in x.items()}
        return self._apply_field(DEFAULT_KEY, x, forward)

    def _apply_field(self, key: str, x: Any, forward: bool) -> torch.Tensor:
        field = self[key]
        return field.normalize(x) if forward else field.unnormalize(x)

    def normalize(self, x: Any) -> Any:
        return self._apply_fields(x, forward=True)

    def unnormalize(self, x: Any) -> Any:
        return self._apply_fields(x, forward=False)

    def forward(self, x: Any) -> Any:
        return self.normalize(x)

    @property
    def clip_counts(self) -> dict[str, int]:
        """Per-key number of normalized values clipped since the last reset (host sync)."""
        return {key: int(field.n_clipped.item()) for key, field in self.fields.items()}

    def reset_clip_counts(self) -> None:
        for field in self.fields.values():
            field.reset_clip_count()

    def get_input_stats(self) -> dict[str, dict[str, torch.Tensor]]:
        return {key: field.get_input_stats() for key, field in self.fields.items()}

    # ------------------------------------------------------------------ state dict
    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs
    ):
        # Create fields named in the state dict that this (possibly fresh) instance lacks;
        # their buffers take the saved shapes when the child loads.
        field_prefix = prefix + "fields."
        for full_key in state_dict:
            if not full_key.startswith(field_prefix):
                continue
            name = full_key[len(field_prefix) :].split(".", 1)[0]
            if name not in self.fields:
                self.fields[name] = SingleFieldLinearNormalizer().to(self._device_anchor.device)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs
        )
