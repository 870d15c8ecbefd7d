"""EMAModel: warm-up decay, averaging rules, state save/restore."""

import copy

import pytest
import torch
from torch import nn

from diffpour.model.diffusion.ema_model import EMAModel


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(4, 3)
        self.bn = nn.BatchNorm1d(3)
        self.frozen = nn.Parameter(torch.zeros(2), requires_grad=False)

    def forward(self, x):
        return self.bn(self.linear(x))


def expected_decay(step, update_after_step=0, inv_gamma=1.0, power=0.75, lo=0.0, hi=0.9999):
    n = max(0, step - update_after_step - 1)
    if n <= 0:
        return 0.0
    return max(lo, min(1 - (1 + n / inv_gamma) ** -power, hi))


def test_decay_follows_the_warmup_schedule_and_its_bounds():
    ema = EMAModel(
        Net(), update_after_step=5, inv_gamma=2.0, power=0.5, min_value=0.1, max_value=0.9
    )
    for step in (0, 5, 6, 7, 20, 1000, 10**6):
        assert ema.get_decay(step) == pytest.approx(expected_decay(step, 5, 2.0, 0.5, 0.1, 0.9))
    assert ema.get_decay(6) == 0.0 and ema.get_decay(10**6) == 0.9
    default = EMAModel(Net())
    assert default.get_decay(10_001) == pytest.approx(1 - 10_001**-0.75)
    assert default.get_decay(10**9) == 0.9999


def test_step_averages_trainable_parameters_and_copies_the_rest():
    torch.manual_seed(0)
    model = Net()
    ema = EMAModel(copy.deepcopy(model))
    ema.step(model)  # decay 0: the average starts as a copy
    assert ema.decay == 0.0
    torch.testing.assert_close(ema.model.linear.weight, model.linear.weight)

    history = []
    for _ in range(3):
        before = ema.model.linear.weight.detach().clone()
        with torch.no_grad():
            model.linear.weight.add_(torch.randn_like(model.linear.weight))
            model.frozen.add_(1.0)
        model.train()
        model(torch.randn(8, 4))  # moves the BatchNorm running statistics
        ema.step(model)
        d = ema.decay
        history.append(d)
        torch.testing.assert_close(
            ema.model.linear.weight, d * before + (1 - d) * model.linear.weight.detach()
        )
        torch.testing.assert_close(ema.model.bn.running_mean, model.bn.running_mean)
        torch.testing.assert_close(ema.model.frozen, model.frozen)
    assert history == pytest.approx([expected_decay(s) for s in (1, 2, 3)])
    assert 0 < history[1] < history[2]
    assert not ema.model.training and not any(p.requires_grad for p in ema.model.parameters())


def test_state_round_trip_continues_identically(tmp_path):
    torch.manual_seed(0)
    model = Net()
    ema = EMAModel(copy.deepcopy(model), update_after_step=2, power=0.6)
    for _ in range(7):
        with torch.no_grad():
            model.linear.weight.mul_(0.9).add_(0.1)
        ema.step(model)
    path = tmp_path / "ema.pt"
    torch.save({"ema": ema.state_dict(), "weights": ema.model.state_dict()}, path)
    saved = torch.load(path, weights_only=True)
    assert saved["ema"]["optimization_step"] == 7
    assert saved["ema"]["decay"] == pytest.approx(expected_decay(6, 2, 1.0, 0.6))

    restored_model = Net()
    restored_model.load_state_dict(saved["weights"])
    restored = EMAModel(restored_model)
    restored.load_state_dict(saved["ema"])
    assert (restored.optimization_step, restored.update_after_step, restored.power) == (7, 2, 0.6)
    ema.step(model)
    restored.step(model)
    assert restored.decay == ema.decay
    torch.testing.assert_close(restored.model.linear.weight, ema.model.linear.weight)
    with pytest.raises(KeyError, match="optimization_step"):
        restored.load_state_dict({"decay": 0.5})
