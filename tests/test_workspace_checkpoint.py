"""Checkpoint files, top-k bookkeeping, the JSON-lines log and the obs-variant selection."""

import json
import os

import hydra
import numpy as np
import pytest
import torch

from diffpour.common.checkpoint import (
    Checkpoint,
    CheckpointError,
    TopKCheckpointManager,
    check_plain,
    load_checkpoint,
    remove_stale_tmp_files,
    save_checkpoint,
)
from diffpour.common.config import select_shape_meta
from diffpour.common.json_logger import JsonLogger
from diffpour.dataset.sim_pouring_dataset import make_sim_pouring_dataset
from diffpour.policy.loading import config_from_checkpoint
from diffpour.workspace.base_workspace import capture_rng_state, restore_rng_state
from diffpour.workspace.config_util import checkpoint_run_dir, resolve_device

TASK_SHAPE_META = {
    "obs": {
        "camera_0": {"shape": [3, 24, 32], "type": "rgb"},
        "camera_1": {"shape": [3, 24, 32], "type": "rgb"},
        "robot_state": {"shape": [16], "type": "low_dim"},
        "joint_torque": {"shape": [14], "type": "low_dim"},
    },
    "action": {"shape": [16]},
}


def _state():
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.95, 0.999))
    model(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    return {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "counters": {"epoch": 3, "global_step": 17},
        "rng": capture_rng_state(),
    }


def test_round_trip_is_weights_only_readable(tmp_path):
    path = tmp_path / "ckpts" / "latest.ckpt"
    state = _state()
    save_checkpoint(path, "a: 1\n", state, config_source_yaml="a: ${b}\n")

    raw = torch.load(path, weights_only=True)  # refuses any pickled class or function
    assert raw["state"]["counters"] == {"epoch": 3, "global_step": 17}
    loaded = load_checkpoint(path)
    assert loaded.config_yaml == "a: 1\n"
    assert loaded.config_source_yaml == "a: ${b}\n"
    for key, value in state["model"].items():
        assert torch.equal(loaded.state["model"][key], value)
    assert loaded.state["optimizer"]["param_groups"][0]["betas"] == (0.95, 0.999)
    assert not list(path.parent.glob(".*.tmp")), "the temporary file must be gone"


def test_refuses_objects_that_would_need_pickled_code(tmp_path):
    path = tmp_path / "latest.ckpt"
    save_checkpoint(path, "old: true\n", {"x": torch.zeros(2)})
    with pytest.raises(TypeError, match=r"state\['bad'\]\[0\] is a numpy.ndarray"):
        save_checkpoint(path, "new: true\n", {"bad": [np.zeros(3)]})
    with pytest.raises(TypeError, match="Linear"):
        check_plain({"module": torch.nn.Linear(1, 1)})
    # The refused save left the previous checkpoint untouched.
    assert load_checkpoint(path).config_yaml == "old: true\n"


def test_damaged_or_foreign_files_get_a_clear_error(tmp_path):
    path = tmp_path / "latest.ckpt"
    save_checkpoint(path, "a: 1\n", {"x": torch.arange(1000)})
    data = path.read_bytes()
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.ckpt: cannot be read"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(1)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt: not a diffpour checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="missing.ckpt: no such file"):
        load_checkpoint(tmp_path / "missing.ckpt")


def test_rng_state_round_trip_through_a_checkpoint(tmp_path):
    torch.manual_seed(5)
    np.random.seed(5)
    path = tmp_path / "rng.ckpt"
    save_checkpoint(path, "", {"rng": capture_rng_state()})
    expected = (torch.rand(3), np.random.rand(3), __import__("random").random())
    torch.manual_seed(99)
    np.random.seed(99)
    restore_rng_state(load_checkpoint(path).state["rng"])
    got = (torch.rand(3), np.random.rand(3), __import__("random").random())
    assert torch.equal(expected[0], got[0])
    assert np.array_equal(expected[1], got[1])
    assert expected[2] == got[2]


def test_stale_temporary_files_are_removed(tmp_path):
    stale = tmp_path / ".latest.ckpt.12345.tmp"
    stale.write_bytes(b"partial")
    keep = tmp_path / "latest.ckpt"
    keep.write_bytes(b"complete")
    assert remove_stale_tmp_files(tmp_path) == [stale]
    assert keep.exists() and not stale.exists()


def test_topk_keeps_the_best_and_survives_a_restart(tmp_path):
    latest = tmp_path / "latest.ckpt"
    manager = TopKCheckpointManager(tmp_path, "val/loss", mode="min", k=2)
    for epoch, loss in [(1, 0.9), (2, 0.5), (3, 0.7), (4, 0.8), (5, 0.2)]:
        save_checkpoint(latest, f"epoch: {epoch}\n", {"epoch": epoch})
        name, evicted = manager.propose(epoch, {"val/loss": loss})
        manager.commit(latest, name, evicted)
    files = sorted(p.name for p in tmp_path.glob("epoch=*.ckpt"))
    assert files == ["epoch=0002-val_loss=0.5000.ckpt", "epoch=0005-val_loss=0.2000.ckpt"]
    assert load_checkpoint(tmp_path / files[0]).state["epoch"] == 2

    # A restart restores the ranking; entries whose file is missing drop out.
    state = manager.state_dict()
    (tmp_path / files[1]).unlink()
    restored = TopKCheckpointManager(tmp_path, "val/loss", mode="min", k=2)
    restored.load_state_dict(state)
    assert restored.entries == {"epoch=0002-val_loss=0.5000.ckpt": 0.5}

    best_max = TopKCheckpointManager(tmp_path, "score", mode="max", k=1)
    assert best_max.propose(1, {"score": 0.1})[0] is not None
    assert best_max.propose(2, {"score": 0.05}) == (None, [])
    assert best_max.propose(3, {"other": 1.0}) == (None, [])
    with pytest.raises(ValueError, match="topk.mode"):
        TopKCheckpointManager(tmp_path, "score", mode="best")


def test_json_logger_truncates_a_resumed_history(tmp_path):
    path = tmp_path / "logs.json.txt"
    with JsonLogger(path) as log:
        for step in range(5):
            log.log({"global_step": step, "train_loss": torch.tensor(1.0 / (step + 1))})
        log.log({"global_step": 5, "val_loss": float("nan")})
    with open(path, "a") as f:
        f.write('{"global_step": 6, "train_lo')  # a line torn by a kill
    logger = JsonLogger(path)
    assert [r["global_step"] for r in logger.read()] == [0, 1, 2, 3, 4, 5]
    assert logger.read()[5]["val_loss"] is None
    logger.truncate_after(2)
    with logger:
        logger.log({"global_step": 3, "train_loss": 0.1})
    lines = path.read_text().splitlines()
    assert [json.loads(line)["global_step"] for line in lines] == [0, 1, 2, 3]
    assert json.loads(lines[3])["train_loss"] == 0.1


def test_select_shape_meta_restricts_the_task_to_the_variant():
    meta = select_shape_meta(TASK_SHAPE_META, ["robot_state", "camera_0"])
    assert list(meta["obs"]) == ["camera_0", "robot_state"]
    assert meta["action"] == {"shape": [16]}
    with pytest.raises(ValueError, match=r"\['wrist_cam'\].*available observation keys: "
                       r"\['camera_0', 'camera_1', 'robot_state', 'joint_torque'\]"):
        select_shape_meta(TASK_SHAPE_META, ["camera_0", "wrist_cam"])
    with pytest.raises(ValueError, match="twice"):
        select_shape_meta(TASK_SHAPE_META, ["camera_0", "camera_0"])


def test_checkpoint_run_dir(tmp_path):
    in_run = tmp_path / "runs" / "a" / "checkpoints" / "latest.ckpt"
    elsewhere = tmp_path / "elsewhere" / "model.ckpt"
    for path in (in_run, elsewhere):
        path.parent.mkdir(parents=True)
        path.write_bytes(b"")
    assert checkpoint_run_dir(str(in_run)) == os.path.join(tmp_path, "runs", "a")
    assert checkpoint_run_dir(str(elsewhere)) == str(elsewhere.parent)
    assert checkpoint_run_dir(str(tmp_path / "missing.ckpt")) == "outputs"


def test_device_auto_picks_cuda_only_when_available():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def test_checkpoints_naming_a_moved_component_still_load():
    # Written before make_sim_pouring_dataset moved from diffpour.sim.dataset.
    old = "task:\n  dataset:\n    _target_: diffpour.sim.dataset.make_sim_pouring_dataset\n"
    checkpoint = Checkpoint(config_yaml=old, config_source_yaml=old)
    for resolved in (False, True):
        target = config_from_checkpoint(checkpoint, resolved=resolved).task.dataset._target_
        assert target == "diffpour.dataset.sim_pouring_dataset.make_sim_pouring_dataset"
        assert hydra.utils.get_method(target) is make_sim_pouring_dataset
