"""ResNet: torchvision naming, strict state-dict loading, GroupNorm swap, keypoint head."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from diffpour.model.vision.resnet import ResNet, get_resnet
from diffpour.model.vision.spatial_softmax import SpatialSoftmax

BN_SUFFIXES = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def torchvision_resnet18_layout() -> dict[str, tuple[int, ...]]:
    """torchvision resnet18 ``state_dict()`` keys (in order) and shapes, written out."""
    layout: dict[str, tuple[int, ...]] = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix: str, c: int) -> None:
        for suffix in BN_SUFFIXES:
            layout[f"{prefix}.{suffix}"] = () if suffix == "num_batches_tracked" else (c,)

    bn("bn1", 64)
    c_in = 64
    for layer, planes in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            first_in = c_in if block == 0 else planes
            layout[f"{p}.conv1.weight"] = (planes, first_in, 3, 3)
            bn(f"{p}.bn1", planes)
            layout[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            bn(f"{p}.bn2", planes)
            if block == 0 and layer > 1:
                layout[f"{p}.downsample.0.weight"] = (planes, c_in, 1, 1)
                bn(f"{p}.downsample.1", planes)
        c_in = planes
    layout["fc.weight"] = (1000, 512)
    layout["fc.bias"] = (1000,)
    return layout


def random_torchvision_state(with_batch_counter: bool, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict in torchvision's format filled with seeded random values."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in torchvision_resnet18_layout().items():
        if key.endswith("num_batches_tracked"):
            if with_batch_counter:
                state[key] = torch.tensor(1000, dtype=torch.long)
            continue
        if key.endswith("running_var"):
            value = 0.5 + torch.rand(shape, generator=g)
        elif key.endswith("running_mean") or key.endswith("bias"):
            value = 0.1 * torch.randn(shape, generator=g)
        elif ".bn" in key or "bn1" in key or "downsample.1" in key:
            value = 1.0 + 0.1 * torch.randn(shape, generator=g)
        else:
            fan_in = max(1, int(torch.tensor(shape[1:]).prod())) if len(shape) > 1 else 1
            value = torch.randn(shape, generator=g) * (2.0 / fan_in) ** 0.5
        state[key] = value
    return state


def reference_resnet18_features(state: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Independent functional ResNet-18 (eval-mode BatchNorm) -> last feature map."""

    def bn(h, p):
        return F.batch_norm(
            h,
            state[f"{p}.running_mean"],
            state[f"{p}.running_var"],
            state[f"{p}.weight"],
            state[f"{p}.bias"],
            training=False,
            eps=1e-5,
        )

    h = F.relu(bn(F.conv2d(x, state["conv1.weight"], stride=2, padding=3), "bn1"))
    h = F.max_pool2d(h, 3, stride=2, padding=1)
    for layer in range(1, 5):
        for block in range(2):
            p = f"layer{layer}.{block}"
            stride = 2 if (layer > 1 and block == 0) else 1
            out = F.relu(
                bn(F.conv2d(h, state[f"{p}.conv1.weight"], stride=stride, padding=1), f"{p}.bn1")
            )
            out = bn(F.conv2d(out, state[f"{p}.conv2.weight"], padding=1), f"{p}.bn2")
            if f"{p}.downsample.0.weight" in state:
                h = bn(
                    F.conv2d(h, state[f"{p}.downsample.0.weight"], stride=stride),
                    f"{p}.downsample.1",
                )
            h = F.relu(out + h)
    return h


def test_resnet18_state_dict_names_and_shapes_match_torchvision():
    layout = torchvision_resnet18_layout()
    assert len(layout) == 122  # 102 tensors + 20 BatchNorm num_batches_tracked counters
    assert sum(not k.endswith("num_batches_tracked") for k in layout) == 102
    state = ResNet("resnet18").state_dict()
    assert list(state) == list(layout)
    assert {k: tuple(v.shape) for k, v in state.items()} == layout


@pytest.mark.parametrize(
    "name, n_params",
    [("resnet18", 11_689_512), ("resnet34", 21_797_672), ("resnet50", 25_557_032)],
)
def test_resnet_parameter_counts_match_torchvision(name, n_params):
    assert sum(p.numel() for p in ResNet(name).parameters()) == n_params


@pytest.mark.parametrize("with_batch_counter", [True, False])
def test_torchvision_file_loads_strictly_and_gives_the_same_features(tmp_path, with_batch_counter):
    # Released torchvision files predate num_batches_tracked (102 keys); newer saves have 122.
    state = random_torchvision_state(with_batch_counter)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)

    encoder = get_resnet("resnet18", weights=path, norm="batch", head="avgpool").eval()
    assert encoder.pretrained and encoder.feature_dim == 512
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        feature_map = reference_resnet18_features(state, x)
        torch.testing.assert_close(
            encoder.backbone.forward_features(x), feature_map, rtol=1e-4, atol=1e-4
        )
        torch.testing.assert_close(encoder(x), feature_map.mean(dim=(-2, -1)), rtol=1e-4, atol=1e-4)

        # A plain ResNet that loaded the same tensors gives the same ImageNet logits.
        classifier = ResNet("resnet18").eval()
        classifier.load_state_dict(state, strict=True)
        logits = F.linear(feature_map.mean(dim=(-2, -1)), state["fc.weight"], state["fc.bias"])
        torch.testing.assert_close(classifier(x), logits, rtol=1e-4, atol=1e-4)


def test_incomplete_file_is_refused_with_its_path(tmp_path):
    state = random_torchvision_state(True)
    del state["layer3.1.conv2.weight"]
    path = tmp_path / "broken.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"(?s)broken\.pth.*layer3\.1\.conv2\.weight"):
        get_resnet("resnet18", weights=path, norm="batch")
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        get_resnet("resnet18", weights=tmp_path / "missing.pth")


def test_group_norm_swap_leaves_no_batchnorm_and_keeps_affine_weights(tmp_path):
    state = random_torchvision_state(True)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    encoder = get_resnet("resnet18", weights=path, norm="group")
    modules = dict(encoder.named_modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in modules.values())
    group_norms = {n: m for n, m in modules.items() if isinstance(m, nn.GroupNorm)}
    assert len(group_norms) == 20
    for name, gn in group_norms.items():
        assert gn.num_groups == gn.num_channels // 16
        bn_name = name.removeprefix("backbone.")
        torch.testing.assert_close(gn.weight.detach(), state[f"{bn_name}.weight"])
        torch.testing.assert_close(gn.bias.detach(), state[f"{bn_name}.bias"])

    # A GroupNorm trunk saved to a file loads back into norm="group" exactly ...
    gn_path = tmp_path / "resnet18_gn.pth"
    torch.save(encoder.backbone.state_dict(), gn_path)
    reloaded = get_resnet("resnet18", weights=gn_path, norm="group", head="avgpool").eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(
            reloaded.backbone.forward_features(x), encoder.eval().backbone.forward_features(x)
        )
    # ... but cannot become a BatchNorm network.
    with pytest.raises(ValueError, match="norm='group'"):
        get_resnet("resnet18", weights=gn_path, norm="batch")


def test_spatial_softmax_encoder_outputs_64_features_per_image():
    for name in ("resnet18", "resnet34"):
        encoder = get_resnet(name, norm="group", head="spatial_softmax", num_keypoints=32)
        assert encoder.feature_dim == 64 and not encoder.pretrained
        with torch.no_grad():
            out = encoder(torch.rand(2, 3, 72, 96))
        assert out.shape == (2, 64) and torch.isfinite(out).all()


def test_spatial_softmax_finds_the_peak_of_a_feature_map():
    head = SpatialSoftmax(in_channels=1, num_keypoints=1, temperature=0.01)
    with torch.no_grad():
        head.keypoint_conv.weight.fill_(1.0)
        head.keypoint_conv.bias.zero_()
    feature_map = torch.zeros(1, 1, 5, 7)
    feature_map[0, 0, 1, 5] = 10.0  # row 1 of 5, column 5 of 7
    keypoint = head.keypoints(feature_map)[0, 0]
    torch.testing.assert_close(
        keypoint, torch.tensor([-1 + 2 * 5 / 6, -1 + 2 * 1 / 4]), atol=1e-4, rtol=0
    )
