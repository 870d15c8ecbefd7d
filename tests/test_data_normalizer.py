"""LinearNormalizer: limits / gaussian fits, round trips, zero range, clipping, state dict."""

import numpy as np
import pytest
import torch
from torch import nn

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer


def _data(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "robot_state": rng.uniform(-2.0, 3.0, size=(50, 4, 16)).astype(np.float32),
        "action": rng.normal(5.0, 2.0, size=(200, 16)).astype(np.float32),
    }


def test_limits_maps_to_minus_one_one_and_round_trips():
    data = _data()
    norm = LinearNormalizer().fit(data, mode="limits")
    out = norm.normalize({k: torch.from_numpy(v) for k, v in data.items()})
    for key, value in out.items():
        flat = value.reshape(-1, value.shape[-1])
        torch.testing.assert_close(flat.min(0).values, -torch.ones(16), atol=1e-5, rtol=0)
        torch.testing.assert_close(flat.max(0).values, torch.ones(16), atol=1e-5, rtol=0)
        back = norm.unnormalize({key: value})[key]
        torch.testing.assert_close(back, torch.from_numpy(data[key]), atol=1e-4, rtol=1e-5)


def test_gaussian_gives_zero_mean_unit_std():
    data = _data()
    norm = LinearNormalizer().fit(data, mode="gaussian")
    y = norm["action"].normalize(data["action"])
    torch.testing.assert_close(y.mean(0), torch.zeros(16), atol=1e-4, rtol=0)
    torch.testing.assert_close(y.std(0, unbiased=False), torch.ones(16), atol=1e-4, rtol=0)


def test_zero_range_dimension_is_finite_and_centred():
    x = np.random.default_rng(1).uniform(-1, 1, size=(30, 3)).astype(np.float32)
    x[:, 1] = 0.7  # a gripper that never moves
    for mode in ("limits", "gaussian"):
        field = SingleFieldLinearNormalizer.create_fit(x, mode=mode)
        y = field.normalize(x)
        assert torch.isfinite(y).all()
        torch.testing.assert_close(y[:, 1], torch.zeros(30), atol=1e-6, rtol=0)
        torch.testing.assert_close(field.unnormalize(y), torch.from_numpy(x), atol=1e-5, rtol=0)


def test_tensor_input_uses_default_field():
    x = torch.linspace(0, 10, 11).reshape(11, 1)
    norm = LinearNormalizer().fit(x)
    y = norm.normalize(x)
    assert y.min().item() == pytest.approx(-1.0) and y.max().item() == pytest.approx(1.0)


def test_clip_margin_clips_and_counts():
    x = np.linspace(0.0, 1.0, 101, dtype=np.float32).reshape(-1, 1).repeat(2, axis=1)
    norm = LinearNormalizer().fit({"joint_torque": x}, clip_margin=0.5)
    spike = torch.tensor([[0.5, 5.0], [-3.0, 0.25], [1.2, 0.9]])  # 1.2 -> 1.4 stays inside
    y = norm.normalize({"joint_torque": spike})["joint_torque"]
    assert y.max().item() == pytest.approx(1.5) and y.min().item() == pytest.approx(-1.5)
    assert y[2, 0].item() == pytest.approx(1.4, abs=1e-5)
    assert norm.clip_counts == {"joint_torque": 2}
    norm.reset_clip_counts()
    assert norm.clip_counts == {"joint_torque": 0}


def test_identity_and_setitem():
    norm = LinearNormalizer()
    norm["camera_0"] = SingleFieldLinearNormalizer.create_identity()
    img = torch.rand(2, 3, 3, 8, 8)
    torch.testing.assert_close(norm.normalize({"camera_0": img})["camera_0"], img)
    with pytest.raises(KeyError, match="robot_state"):
        norm.normalize({"robot_state": torch.zeros(3)})
    with pytest.raises(TypeError):
        norm["x"] = nn.Linear(2, 2)


def test_state_dict_into_fresh_instance_and_inside_parent_module(tmp_path):
    data = _data()
    norm = LinearNormalizer().fit(data, mode="limits", clip_margin={"robot_state": 0.2})
    norm["camera_0"] = SingleFieldLinearNormalizer.create_identity()

    class Policy(nn.Module):
        def __init__(self):
            super().__init__()
            self.normalizer = LinearNormalizer()
            self.head = nn.Linear(2, 2)

    src = Policy()
    src.normalizer.update(norm)
    sd = src.state_dict()
    assert "normalizer.fields.action.scale" in sd

    dst = Policy()
    dst.load_state_dict(sd)  # strict: fields are created on demand with saved shapes
    x = torch.from_numpy(data["action"])
    torch.testing.assert_close(dst.normalizer["action"].normalize(x), norm["action"].normalize(x))
    assert torch.isfinite(dst.normalizer["robot_state"].clip_max)
    assert not torch.isfinite(dst.normalizer["action"].clip_max)

    # Saved with torch.save and re-read with weights_only=True (no pickled code).
    torch.save(norm.state_dict(), tmp_path / "norm.pt")
    fresh = LinearNormalizer()
    fresh.load_state_dict(torch.load(tmp_path / "norm.pt", weights_only=True))
    assert sorted(fresh.keys()) == sorted(norm.keys())
    torch.testing.assert_close(
        fresh.unnormalize({"action": torch.zeros(16)})["action"],
        norm.unnormalize({"action": torch.zeros(16)})["action"],
    )


def test_fit_refuses_bad_input():
    with pytest.raises(ValueError, match="mode"):
        LinearNormalizer().fit({"a": np.zeros((3, 2))}, mode="minmax")
    with pytest.raises(ValueError, match="NaN"):
        LinearNormalizer().fit({"a": np.array([[0.0, np.nan]])})


def test_clipping_survives_state_dict_round_trip():
    x = np.linspace(-1.0, 1.0, 21, dtype=np.float32).reshape(-1, 1)
    norm = LinearNormalizer().fit({"joint_torque": x}, clip_margin=0.1)
    fresh = LinearNormalizer()
    fresh.load_state_dict(norm.state_dict())
    y = fresh.normalize({"joint_torque": torch.tensor([[10.0], [0.0]])})["joint_torque"]
    torch.testing.assert_close(y, torch.tensor([[1.1], [0.0]]))
    assert fresh.clip_counts == {"joint_torque": 1}


def test_uint8_images_map_to_unit_range():
    field = SingleFieldLinearNormalizer.create_identity()
    frames = torch.randint(0, 256, (2, 3, 3, 6, 8), dtype=torch.uint8)
    out = field.normalize(frames)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, frames.float() / 255.0)


def test_normalizer_moves_with_its_module():
    # Module.to()/.double() must reach the fitted buffers (a policy moves to its device).
    normalizer = LinearNormalizer()
    normalizer.fit({"x": torch.randn(50, 3)})
    parent = torch.nn.ModuleDict({"normalizer": normalizer}).double()
    out = parent["normalizer"].normalize({"x": torch.randn(4, 3, dtype=torch.float64)})
    assert out["x"].dtype == torch.float64
