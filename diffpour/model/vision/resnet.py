"""ResNet image encoders with torchvision-compatible parameter names.

``ResNet`` reproduces torchvision's ``resnet18/34/50`` module tree (``conv1``, ``bn1``,
``layer1.0.conv1``, ..., ``fc``), so a torchvision state dict saved to a local file loads
with ``strict=True`` and yields the same features. ``get_resnet`` turns it into a feature
encoder ``(B, 3, H, W) -> (B, F)``:

- ``norm="group"`` replaces every BatchNorm by GroupNorm with ``channels // 16`` groups (as
  the original real-robot configuration; GroupNorm behaves the same in train and eval and
  does not depend on the batch composition).
- ``head="spatial_softmax"``: 1x1 conv to ``num_keypoints`` maps on the last feature map,
  soft-argmax x/y per map, then a linear layer (as robomimic's visual core in the original
  hybrid policy): ``F = 2 * num_keypoints``. ``head="avgpool"``: global average pooling,
  ``F`` = channels of the last stage (512 for resnet18/34).

Loading weights (``weights=path``): the file must be a torchvision-format state dict, i.e.
a BatchNorm network. It is loaded strictly into the BatchNorm architecture first; with
``norm="group"`` each BatchNorm is then swapped for a GroupNorm that takes over its affine
``weight`` and ``bias`` (the running statistics have no GroupNorm counterpart and are
dropped). A GroupNorm-format file (no ``running_mean`` keys, e.g. saved from a
``norm="group"`` trunk) loads directly into ``norm="group"``; asking ``norm="batch"`` to
load it raises ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from diffpour.model.vision.spatial_softmax import SpatialSoftmax

NormFactory = Callable[[int], nn.Module]


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


def _conv1x1(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(
        self, c_in: int, planes: int, stride: int, downsample: nn.Module | None, norm: NormFactory
    ):
        super().__init__()
        self.conv1 = _conv3x3(c_in, planes, stride)
        self.bn1 = norm(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = norm(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (stride on the 3x3 conv, as torchvision)."""

    expansion = 4

    def __init__(
        self, c_in: int, planes: int, stride: int, downsample: nn.Module | None, norm: NormFactory
    ):
        super().__init__()
        self.conv1 = _conv1x1(c_in, planes)
        self.bn1 = norm(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = norm(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = norm(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


_ARCHS: dict[str, tuple[type[nn.Module], tuple[int, int, int, int]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet34": (BasicBlock, (3, 4, 6, 3)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """torchvision's ResNet module tree; ``forward`` gives ImageNet logits (B, num_classes)."""

    def __init__(
        self, name: str = "resnet18", num_classes: int = 1000, norm: NormFactory = nn.BatchNorm2d
    ):
        super().__init__()
        if name not in _ARCHS:
            raise ValueError(f"unknown ResNet {name!r}; expected one of {sorted(_ARCHS)}")
        block, layers = _ARCHS[name]
        self.name = name
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        c_in = 64
        for index, (planes, n_blocks) in enumerate(zip((64, 128, 256, 512), layers, strict=True)):
            stride = 1 if index == 0 else 2
            blocks = []
            for b in range(n_blocks):
                downsample = None
                if b == 0 and (stride != 1 or c_in != planes * block.expansion):
                    downsample = nn.Sequential(
                        _conv1x1(c_in, planes * block.expansion, stride),
                        norm(planes * block.expansion),
                    )
                blocks.append(block(c_in, planes, stride if b == 0 else 1, downsample, norm))
                c_in = planes * block.expansion
            setattr(self, f"layer{index + 1}", nn.Sequential(*blocks))
        self.out_channels = c_in
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(c_in, num_classes)
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's initialisation: He-normal convs, unit-scale norms.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> last feature map (B, C, ceil(H/32), ceil(W/32))."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.avgpool(self.forward_features(x)), 1))


def group_norm_for(channels: int) -> nn.GroupNorm:
    """GroupNorm with ``channels // 16`` groups (16 channels per group)."""
    return nn.GroupNorm(num_groups=max(1, channels // 16), num_channels=channels)


def replace_batchnorm_with_groupnorm(module: nn.Module) -> nn.Module:
    """Swap every ``BatchNorm2d`` in ``module`` (in place) for ``group_norm_for``.

    The GroupNorm takes over the BatchNorm's affine weight and bias; running statistics
    are dropped. Returns ``module``.
    """
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d):
            gn = group_norm_for(child.num_features).to(child.weight.device, child.weight.dtype)
            with torch.no_grad():
                gn.weight.copy_(child.weight)
                gn.bias.copy_(child.bias)
            setattr(module, name, gn)
        else:
            replace_batchnorm_with_groupnorm(child)
    return module


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a local state dict (``torch.save`` of tensors, or ``.safetensors``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ResNet weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a torchvision state dict)")
    return state


class ResNetEncoder(nn.Module):
    """ResNet trunk (torchvision names, under ``backbone``) + a pooling head -> (B, F)."""

    def __init__(self, backbone: ResNet, head: nn.Module, feature_dim: int, pretrained: bool):
        super().__init__()
        self.backbone = backbone
        self.head = head
        self.feature_dim = feature_dim
        # Read by the observation encoder to decide what freezing means.
        self.pretrained = pretrained

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feature_map = self.backbone.forward_features(x)
        if isinstance(self.head, SpatialSoftmax) and feature_map.shape[-2:].numel() == 1:
            # A softmax over one position is constant: no signal, no gradient.
            raise ValueError(
                f"images of {x.shape[-2]}x{x.shape[-1]} give a 1x1 feature map, on which "
                "spatial-softmax keypoints are constant; use images larger than 32x32 "
                "(after cropping) or head='avgpool'"
            )
        return self.head(feature_map)


class _GlobalAvgPool(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=(-2, -1))


def get_resnet(
    name: str = "resnet18",
    weights: str | Path | None = None,
    norm: str = "group",
    head: str = "spatial_softmax",
    num_keypoints: int = 32,
) -> ResNetEncoder:
    """Build a ResNet feature encoder; see the module docstring for the options."""
    if norm not in ("group", "batch"):
        raise ValueError(f"norm must be 'group' or 'batch', found {norm!r}")
    if head not in ("spatial_softmax", "avgpool"):
        raise ValueError(f"head must be 'spatial_softmax' or 'avgpool', found {head!r}")

    backbone = ResNet(name)
    if weights is not None:
        state = load_state_dict_file(weights)
        if "fc.weight" not in state:
            # A feature-trunk file without the ImageNet classifier.
            backbone.fc = nn.Identity()
        batchnorm_format = any(k.endswith("running_mean") for k in state)
        if batchnorm_format:
            _load_strict(backbone, state, weights)
            if norm == "group":
                replace_batchnorm_with_groupnorm(backbone)
        elif norm == "group":
            replace_batchnorm_with_groupnorm(backbone)
            _load_strict(backbone, state, weights)
        else:
            raise ValueError(
                f"{weights}: the state dict has no BatchNorm running statistics "
                "(a GroupNorm network?) but norm='batch' was requested; use norm='group'"
            )
    elif norm == "group":
        replace_batchnorm_with_groupnorm(backbone)
    # The ImageNet classifier is not part of the feature encoder.
    backbone.fc = nn.Identity()

    if head == "spatial_softmax":
        pool = SpatialSoftmax(backbone.out_channels, num_keypoints)
        feature_dim = pool.output_dim
    else:
        pool = _GlobalAvgPool()
        feature_dim = backbone.out_channels
    return ResNetEncoder(backbone, pool, feature_dim, pretrained=weights is not None)


def _load_strict(model: nn.Module, state: dict[str, torch.Tensor], source) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise ValueError(
            f"{source}: not a torchvision {getattr(model, 'name', '')} state dict: {error}"
        ) from error
