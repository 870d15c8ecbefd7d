"""The executed chunk's joint error against holding still: the pure function, and its keys in
a tiny training run's log (and the offline eval runner's metrics, which share it)."""

import json
import math

import pytest
import torch
from helpers import tiny_config

from diffpour.common.config import instantiate
from diffpour.env_runner.offline_eval import (
    OfflineActionErrorRunner,
    executed_chunk_errors,
    hold_still_summary,
)
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    LOG_FILE,
    TrainDiffusionUnetHybridWorkspace,
)

KEYS = ("val_chunk_error", "val_hold_still_error", "val_chunk_error_vs_hold_still")
B, HORIZON, TO, TA, DIM, JOINTS = 3, 8, 3, 4, 16, 14


def _batch(action, state):
    return {"action": action, "obs": {"robot_state": state}}


def _still_window():
    """Observed states and a window whose every action is the current state (step TO - 1)."""
    state = torch.randn(B, TO, DIM, generator=torch.Generator().manual_seed(0))
    action = state[:, TO - 1 : TO].repeat(1, HORIZON, 1)
    return state, action


def test_hold_still_error_is_zero_when_the_actions_are_the_current_state():
    state, action = _still_window()
    executed = action[:, TO - 1 : TO - 1 + TA] + 0.5
    chunk, hold_still = executed_chunk_errors(executed, _batch(action, state), TO, TA, 0, JOINTS)
    assert chunk.shape == hold_still.shape == (B,)
    assert torch.equal(hold_still, torch.zeros(B))
    assert torch.allclose(chunk, torch.full((B,), 0.5))


def test_known_offsets_give_known_errors_and_grippers_do_not_count():
    state, action = _still_window()
    action[:, :, :JOINTS] += 0.3  # the demonstration moves 0.3 rad away from the state
    target = action[:, TO - 1 : TO - 1 + TA]
    executed = target.clone()
    executed[..., :JOINTS] -= 0.1  # the policy is 0.1 rad short of it
    executed[..., JOINTS:] += 5.0  # gripper commands: not radians, left out
    chunk, hold_still = executed_chunk_errors(executed, _batch(action, state), TO, TA, 0, JOINTS)
    assert torch.allclose(chunk, torch.full((B,), 0.1), atol=1e-6)
    assert torch.allclose(hold_still, torch.full((B,), 0.3), atol=1e-6)
    summary = hold_still_summary(chunk, hold_still)
    assert summary["chunk_error"] == pytest.approx(0.1, abs=1e-6)
    assert summary["hold_still_error"] == pytest.approx(0.3, abs=1e-6)
    assert summary["chunk_error_vs_hold_still"] == pytest.approx(1 / 3, rel=1e-5)


def test_only_the_executed_steps_count():
    state, action = _still_window()
    latency = 1
    start = TO - 1 + latency
    action[:, :start] += 100.0  # observed steps and the latency gap
    action[:, start + TA :] -= 100.0  # predicted but not executed
    executed = action[:, start : start + TA].clone()
    chunk, hold_still = executed_chunk_errors(
        executed, _batch(action, state), TO, TA, latency, JOINTS
    )
    assert torch.equal(chunk, torch.zeros(B)) and torch.equal(hold_still, torch.zeros(B))
    with pytest.raises(ValueError, match="executed chunk of shape"):
        executed_chunk_errors(executed[:, :-1], _batch(action, state), TO, TA, latency, JOINTS)
    assert math.isnan(hold_still_summary(chunk, hold_still)["chunk_error_vs_hold_still"])


def test_tiny_training_run_logs_the_chunk_error_against_holding_still(
    tmp_path, synthetic_store, one_torch_thread
):
    dataset_path = synthetic_store(seed=2)
    cfg = tiny_config(dataset_path, "training.num_epochs=1", "training.sample_every=1",
                      "training.max_sample_batches=1")
    workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=tmp_path / "run")
    workspace.run()
    records = [json.loads(line) for line in (tmp_path / "run" / LOG_FILE).read_text().splitlines()]
    last = records[-1]
    assert "train_action_mse_error" in last  # the training-batch error is still logged
    # eval.py's offline runner reports the same errors (it shares the function).
    runner = OfflineActionErrorRunner(tmp_path / "eval", instantiate(cfg.task.dataset),
                                      max_windows=8, batch_size=8)
    offline = runner.run(workspace.ema_model)
    for values in ([last[key] for key in KEYS],
                   [offline["offline/" + key.removeprefix("val_")] for key in KEYS]):
        assert all(math.isfinite(v) and v > 0 for v in values), values
        assert values[2] == pytest.approx(values[0] / values[1])
    # No validation windows: nothing is logged, nothing fails.
    assert workspace._val_chunk_errors(workspace.ema_model, [], torch.device("cpu")) == {}
