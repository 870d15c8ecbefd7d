"""Observation encoder: one ResNet per camera (or one shared), low-dim keys appended.

Feature order (fixed): every ``rgb`` key of ``shape_meta["obs"]`` sorted by name, then every
``low_dim`` key sorted by name. For the thesis' force variant (camera_0..2, joint_torque,
robot_state) that is 3 x 64 image features, 14 torques, 16 joint/gripper values: D = 222.

Image path per camera: optional resize -> crop (random in ``train()``, centred in
``eval()``) -> optional ImageNet mean/std normalisation -> ResNet feature encoder. Images
arrive as float in [0, 1] (the dataset and the policy's identity normaliser keep them so).

Freezing (``freeze_rgb=True``): the image encoders keep their weights (``requires_grad``
off), stay in eval mode and run without autograd. This only makes sense for weights loaded
from a file (``get_resnet(weights=...)``, ``rgb_model.pretrained`` is True): a frozen
randomly initialised ResNet is a fixed random projection that never learns the task, so
``freeze_rgb=True`` with a randomly initialised model raises ``ValueError`` instead of
silently training on random features. Train end to end (``freeze_rgb=False``, the default
and what the original hybrid policy does) when no pretrained weights are available.

``channels_last=True`` keeps the image encoders' 4-D weights and their input images in the
channels-last (NHWC) memory format, which oneDNN and cuDNN convolutions prefer. Only the
memory layout changes: parameter names and shapes, checkpoints and results (to float32
rounding) are those of the default layout.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from diffpour.model.vision.crop_randomizer import CropRandomizer

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImagePreprocess(nn.Module):
    """Resize -> crop -> ImageNet normalisation of (B, 3, H, W) images in [0, 1]."""

    def __init__(
        self,
        resize_shape: Sequence[int] | None,
        crop_shape: Sequence[int] | None,
        random_crop: bool,
        imagenet_norm: bool,
    ):
        super().__init__()
        self.resize_shape = None if resize_shape is None else tuple(int(v) for v in resize_shape)
        self.crop = None if crop_shape is None else CropRandomizer(crop_shape, random=random_crop)
        self.imagenet_norm = imagenet_norm
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def output_hw(self, input_hw: Sequence[int]) -> tuple[int, int]:
        hw = self.resize_shape or tuple(input_hw)
        if self.crop is not None:
            if hw[0] < self.crop.crop_h or hw[1] < self.crop.crop_w:
                raise ValueError(
                    f"crop {self.crop.crop_h}x{self.crop.crop_w} is larger than the "
                    f"{hw[0]}x{hw[1]} image it is cut from"
                )
            hw = (self.crop.crop_h, self.crop.crop_w)
        return int(hw[0]), int(hw[1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.resize_shape is not None and tuple(x.shape[-2:]) != self.resize_shape:
            x = F.interpolate(
                x, size=self.resize_shape, mode="bilinear", align_corners=False, antialias=True
            )
        if self.crop is not None:
            x = self.crop(x)
        if self.imagenet_norm:
            x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        return x


def split_obs_keys(shape_meta: Mapping) -> tuple[list[str], list[str]]:
    """(sorted rgb keys, sorted low_dim keys) of ``shape_meta["obs"]``."""
    rgb_keys, low_dim_keys = [], []
    for key, meta in shape_meta["obs"].items():
        obs_type = meta.get("type", "low_dim")
        if obs_type == "rgb":
            shape = tuple(meta["shape"])
            if len(shape) != 3 or shape[0] != 3:
                raise ValueError(
                    f"shape_meta obs '{key}': rgb shape must be [3, H, W], found {list(shape)}"
                )
            rgb_keys.append(key)
        elif obs_type == "low_dim":
            low_dim_keys.append(key)
        else:
            raise ValueError(
                f"shape_meta obs '{key}': type must be 'rgb' or 'low_dim', found {obs_type!r}"
            )
    return sorted(rgb_keys), sorted(low_dim_keys)


class MultiImageObsEncoder(nn.Module):
    """``forward(obs: {key: (B, *shape)}) -> (B, D)``; see the module docstring."""

    def __init__(
        self,
        shape_meta: Mapping,
        rgb_model: nn.Module | None,
        resize_shape: Sequence[int] | None = None,
        crop_shape: Sequence[int] | None = (216, 288),
        random_crop: bool = True,
        share_rgb_model: bool = False,
        imagenet_norm: bool = False,
        freeze_rgb: bool = False,
        channels_last: bool = False,
    ):
        super().__init__()
        self.channels_last = channels_last
        self.rgb_keys, self.low_dim_keys = split_obs_keys(shape_meta)
        self.key_shapes = {
            k: tuple(int(v) for v in m["shape"]) for k, m in shape_meta["obs"].items()
        }
        self.share_rgb_model = share_rgb_model
        self.freeze_rgb = freeze_rgb
        if self.rgb_keys and rgb_model is None:
            raise ValueError(f"rgb keys {self.rgb_keys} need an rgb_model, found None")
        if freeze_rgb and self.rgb_keys and not getattr(rgb_model, "pretrained", False):
            raise ValueError(
                "freeze_rgb=True but the rgb model is randomly initialised (no weights file "
                "was loaded): frozen random features never learn the task. Load weights "
                "with get_resnet(weights=<torchvision state dict path>) or set freeze_rgb=False."
            )

        self.preprocess = nn.ModuleDict(
            {
                k: ImagePreprocess(resize_shape, crop_shape, random_crop, imagenet_norm)
                for k in self.rgb_keys
            }
        )
        out_hw = {k: self.preprocess[k].output_hw(self.key_shapes[k][1:]) for k in self.rgb_keys}
        if share_rgb_model and len(set(out_hw.values())) > 1:
            raise ValueError(
                f"share_rgb_model=True needs one image size for every camera "
                f"after resize/crop, found {out_hw}; set resize_shape or crop_shape"
            )
        if share_rgb_model:
            self.rgb_models = nn.ModuleDict({"shared": rgb_model} if self.rgb_keys else {})
        else:
            # Each camera gets its own copy; the first key reuses the given instance.
            self.rgb_models = nn.ModuleDict(
                {
                    k: rgb_model if i == 0 else copy.deepcopy(rgb_model)
                    for i, k in enumerate(self.rgb_keys)
                }
            )
        if freeze_rgb:
            self.rgb_models.requires_grad_(False)
            self.rgb_models.eval()
        if channels_last:
            self.rgb_models.to(memory_format=torch.channels_last)
        self._feature_dim = self._compute_feature_dim()

    # ------------------------------------------------------------------ shapes
    def _rgb_feature_dim(self, key: str) -> int:
        model = self.rgb_models["shared" if self.share_rgb_model else key]
        if hasattr(model, "feature_dim"):
            return int(model.feature_dim)
        # Unknown model: run one dummy image through it (eval mode, no autograd).
        was_training = model.training
        model.eval()
        with torch.no_grad():
            param = next(model.parameters(), None)
            h, w = self.preprocess[key].output_hw(self.key_shapes[key][1:])
            dummy = torch.zeros(1, 3, h, w, device=None if param is None else param.device)
            out = model(dummy)
        model.train(was_training)
        return int(out.reshape(1, -1).shape[1])

    def _compute_feature_dim(self) -> int:
        dim = sum(self._rgb_feature_dim(k) for k in self.rgb_keys)
        for key in self.low_dim_keys:
            dim += int(torch.Size(self.key_shapes[key]).numel())
        return dim

    def output_shape(self) -> tuple[int]:
        return (self._feature_dim,)

    # ------------------------------------------------------------------ modes
    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_rgb:
            self.rgb_models.eval()
        return self

    # ------------------------------------------------------------------ forward
    def _check(self, obs: Mapping[str, torch.Tensor]) -> int:
        batch = None
        for key in (*self.rgb_keys, *self.low_dim_keys):
            if key not in obs:
                raise ValueError(
                    f"obs is missing key '{key}' (expected shape "
                    f"(B, {', '.join(map(str, self.key_shapes[key]))}))"
                )
            x = obs[key]
            expected = self.key_shapes[key]
            if tuple(x.shape[1:]) != expected or (batch is not None and x.shape[0] != batch):
                b = "B" if batch is None else str(batch)
                raise ValueError(
                    f"obs '{key}': expected shape ({b}, "
                    f"{', '.join(map(str, expected))}), found {tuple(x.shape)}"
                )
            batch = x.shape[0]
        return int(batch or 0)

    def _encode_rgb(self, model: nn.Module, x: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.freeze_rgb:
            with torch.no_grad():
                return model(x)
        return model(x)

    def encode_rgb(self, images: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Image features {key: (N, F)} of the images {key: (N, 3, H, W)} of every rgb key."""
        batch = next(iter(images.values())).shape[0] if images else 0
        processed = [self.preprocess[k](images[k]) for k in self.rgb_keys]
        if self.share_rgb_model:
            # One pass over all cameras (same size, checked in __init__).
            out = self._encode_rgb(self.rgb_models["shared"], torch.cat(processed, dim=0))
            return dict(zip(self.rgb_keys, out.reshape(len(processed), batch, -1).unbind(0),
                            strict=True))
        return {
            key: self._encode_rgb(self.rgb_models[key], img).reshape(batch, -1)
            for key, img in zip(self.rgb_keys, processed, strict=True)
        }

    def combine(
        self, rgb_features: Mapping[str, torch.Tensor], obs: Mapping[str, torch.Tensor]
    ) -> torch.Tensor:
        """(N, D): the image features of :meth:`encode_rgb`, then the low-dim keys of ``obs``."""
        features = [rgb_features[k] for k in self.rgb_keys]
        batch = features[0].shape[0] if features else obs[self.low_dim_keys[0]].shape[0]
        features += [obs[key].reshape(batch, -1) for key in self.low_dim_keys]
        return torch.cat(features, dim=-1)

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        self._check(obs)
        return self.combine(self.encode_rgb({k: obs[k] for k in self.rgb_keys}), obs)
