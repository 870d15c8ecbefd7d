"""PouringImageDataset and the synthetic kuka_pouring store, on real zarr stores."""

import cv2
import numpy as np
import pytest
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.synthetic import make_synthetic_episode, write_synthetic_pouring_dataset

SHAPE_META = {
    "obs": {
        "camera_0": {"shape": [3, 24, 32], "type": "rgb"},
        "camera_2": {"shape": [3, 12, 16], "type": "rgb"},  # stored 24x32: resized on load
        "robot_state": {"shape": [16], "type": "low_dim"},
        "joint_torque": {"shape": [14], "type": "low_dim"},
    },
    "action": {"shape": [16]},
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("pour") / "synthetic.zarr"
    return write_synthetic_pouring_dataset(
        path, n_episodes=6, episode_length=30, image_shape=(24, 32), seed=1
    )


def test_synthetic_store_follows_schema(store):
    rb = ReplayBuffer.open(store)
    assert rb.n_episodes == 6 and rb.n_steps == 180
    expected = {
        "camera_0": ((24, 32, 3), np.uint8),
        "camera_1": ((24, 32, 3), np.uint8),
        "camera_2": ((24, 32, 3), np.uint8),
        "robot_state": ((16,), np.float32),
        "joint_torque": ((14,), np.float32),
        "action": ((16,), np.float32),
        "ee_wrench": ((12,), np.float32),
        "timestamp": ((), np.float64),
    }
    assert sorted(rb.keys()) == sorted(expected)
    for key, (shape, dtype) in expected.items():
        assert rb[key].shape[1:] == shape and rb[key].dtype == dtype, key
    ep = rb.get_episode(2)
    np.testing.assert_allclose(np.diff(ep["timestamp"]), 0.1, atol=1e-9)
    np.testing.assert_array_equal(ep["action"][:-1], ep["robot_state"][1:])  # action = next
    grippers = ep["robot_state"][:, 14:]
    assert grippers.min() >= 0 and grippers.max() <= 1
    assert grippers[0].max() < 0.5 and grippers[-1].min() > 0.5  # both grasp during the demo
    # Right gripper closes first.
    assert np.argmax(grippers[:, 1] > 0.5) < np.argmax(grippers[:, 0] > 0.5)
    assert np.abs(np.diff(ep["robot_state"][:, :14], axis=0)).max() < 0.5  # smooth
    # Images follow the state: frames of one episode differ over time.
    frames = ep["camera_0"].astype(int)
    assert np.abs(frames[0] - frames[-1]).mean() > 1.0


def test_synthetic_torque_depends_on_state():
    rng = np.random.default_rng(0)
    ep = make_synthetic_episode(rng, 50, image_shape=(8, 8), cameras=())
    # Left shoulder torque: gravity term of the joint angles, heavier once grasped.
    q = ep["robot_state"][:, :7].astype(np.float64)
    gravity = 30.0 * np.sin(np.cumsum(q, axis=1))[:, 1]
    load = 1.0 + 0.6 * ep["robot_state"][:, 14]
    assert np.corrcoef(ep["joint_torque"][:, 1], gravity * load)[0, 1] > 0.99


def test_sample_shapes_values_and_padding(store):
    ds = PouringImageDataset(store, SHAPE_META, horizon=8, n_obs_steps=3, n_action_steps=6)
    assert len(ds) == 6 * 30  # starts -2 .. L - 8 + 5 per episode
    rb = ReplayBuffer.open(store)
    sample = ds[0]
    obs = sample["obs"]
    assert obs["camera_0"].shape == (3, 3, 24, 32) and obs["camera_0"].dtype == torch.float32
    assert obs["camera_2"].shape == (3, 3, 12, 16)
    assert obs["robot_state"].shape == (3, 16) and obs["joint_torque"].shape == (3, 14)
    assert sample["action"].shape == (8, 16) and sample["action"].dtype == torch.float32
    assert 0.0 <= obs["camera_0"].min() and obs["camera_0"].max() <= 1.0
    # Window 0 starts two steps before episode 0: the first step is repeated.
    state = rb["robot_state"][:]
    np.testing.assert_array_equal(obs["robot_state"].numpy(), state[[0, 0, 0]])
    expected_action = rb["action"][:][[0, 0, 0, 1, 2, 3, 4, 5]]
    np.testing.assert_array_equal(sample["action"].numpy(), expected_action)
    # Window 5 covers steps 3..10; images are the stored frames, resized where asked.
    s5 = ds[5]
    frames = rb["camera_2"][3:6]
    resized = np.stack([cv2.resize(f, (16, 12), interpolation=cv2.INTER_AREA) for f in frames])
    np.testing.assert_allclose(
        s5["obs"]["camera_2"].numpy(), resized.transpose(0, 3, 1, 2) / 255.0, atol=1e-6
    )
    np.testing.assert_allclose(
        s5["obs"]["camera_0"].numpy(), rb["camera_0"][3:6].transpose(0, 3, 1, 2) / 255.0, atol=1e-6
    )
    # Last window of episode 0 ends past the episode: the last action is repeated.
    last = ds[29]["action"].numpy()
    np.testing.assert_array_equal(last[-5:], np.repeat(rb["action"][29:30], 5, axis=0))


def test_disk_and_memory_give_identical_samples(store):
    mem = PouringImageDataset(store, SHAPE_META, in_memory=True)
    disk = PouringImageDataset(store, SHAPE_META, in_memory=False)
    assert mem.replay_buffer.backend == "memory" and disk.replay_buffer.backend == "disk"
    for i in (0, 17, len(mem) - 1):
        a, b = mem[i], disk[i]
        for key in a["obs"]:
            torch.testing.assert_close(a["obs"][key], b["obs"][key], rtol=0, atol=0)
        torch.testing.assert_close(a["action"], b["action"], rtol=0, atol=0)


def _episode_of(ds, sample):
    """Map a sample to its episode through its (episode-unique) robot state."""
    state = ds.replay_buffer["robot_state"][:]
    row = np.flatnonzero((state == sample["obs"]["robot_state"][-1].numpy()).all(1))[0]
    return int(np.searchsorted(ds.replay_buffer.episode_ends, row, side="right"))


def test_val_split_is_disjoint_and_normalizer_uses_train_only(store):
    ds = PouringImageDataset(store, SHAPE_META, val_ratio=0.34, seed=5)
    val = ds.get_validation_dataset()
    train_eps = set(np.flatnonzero(ds.train_mask))
    val_eps = set(np.flatnonzero(val.train_mask))
    assert len(val_eps) == 2 and len(train_eps) == 4
    assert not train_eps & val_eps and train_eps | val_eps == set(range(6))
    assert len(ds) == 4 * 30 and len(val) == 2 * 30
    assert {_episode_of(ds, ds[i]) for i in range(0, len(ds), 7)} <= train_eps
    assert {_episode_of(val, val[i]) for i in range(0, len(val), 7)} <= val_eps

    norm = ds.get_normalizer()
    rb = ds.replay_buffer
    train_actions = np.concatenate([rb.get_episode(e)["action"] for e in sorted(train_eps)])
    all_actions = rb["action"][:]
    np.testing.assert_allclose(norm["action"].input_max.numpy(), train_actions.max(0))
    assert (all_actions.max(0) > train_actions.max(0)).any()  # val data really differs
    torch.testing.assert_close(ds.get_all_actions(), torch.from_numpy(train_actions))
    # RGB keys pass through unchanged; each low-dim obs and the action, through its own
    # field, maps the training rows onto [-1, 1] ("limits" mode), every dimension end to end.
    img = ds[0]["obs"]["camera_0"]
    torch.testing.assert_close(norm["camera_0"].normalize(img), img)
    for key in ("robot_state", "joint_torque", "action"):
        rows = np.concatenate([rb.get_episode(e)[key] for e in sorted(train_eps)])
        y = norm[key].normalize(torch.from_numpy(rows))
        ones = torch.ones(y.shape[-1])
        torch.testing.assert_close(y.amin(0), -ones, rtol=0, atol=1e-5, msg=key)
        torch.testing.assert_close(y.amax(0), ones, rtol=0, atol=1e-5, msg=key)

    small = PouringImageDataset(store, SHAPE_META, val_ratio=0.34, seed=5, max_train_episodes=2)
    assert small.train_mask.sum() == 2 and not (small.train_mask & small.val_mask).any()


def test_shape_meta_mismatch_is_one_error_listing_everything(store):
    bad = {
        "obs": {
            "camera_0": {"shape": [3, 24, 32], "type": "rgb"},
            "camera_5": {"shape": [3, 24, 32], "type": "rgb"},
            "robot_state": {"shape": [14], "type": "low_dim"},
            "gripper_force": {"shape": [2], "type": "low_dim"},
        },
        "action": {"shape": [7]},
    }
    with pytest.raises(ValueError) as info:
        PouringImageDataset(store, bad)
    msg = str(info.value)
    assert str(store) in msg and "4 problem(s)" in msg
    assert "missing key 'data/camera_5'" in msg
    assert "missing key 'data/gripper_force'" in msg
    assert "'data/robot_state': expected per-step shape [14], found [16]" in msg
    assert "'data/action': expected per-step shape [7], found [16]" in msg


def test_nan_is_refused_naming_key_and_episode(tmp_path):
    path = tmp_path / "nan.zarr"
    rb = ReplayBuffer.create(path)
    rng = np.random.default_rng(0)
    for e in range(3):
        ep = make_synthetic_episode(rng, 12, image_shape=(24, 32), cameras=("camera_0",))
        if e == 2:
            ep["joint_torque"][4, 3] = np.nan
            ep["joint_torque"][6, 0] = np.inf
        rb.add_episode(ep)
    meta = {"obs": {"joint_torque": {"shape": [14], "type": "low_dim"}}, "action": {"shape": [16]}}
    expected = r"'data/joint_torque': NaN/Inf in 2 step\(s\), episode\(s\) 2 "
    with pytest.raises(ValueError, match=expected):
        PouringImageDataset(path, meta)


def test_bad_arguments_and_dataloader_with_workers(store):
    with pytest.raises(ValueError, match="torque_representation"):
        PouringImageDataset(store, SHAPE_META, torque_representation="filtered")
    ds = PouringImageDataset(store, SHAPE_META)
    loader = torch.utils.data.DataLoader(ds, batch_size=16, num_workers=2, shuffle=True)
    batch = next(iter(loader))
    assert batch["obs"]["camera_0"].shape == (16, 3, 3, 24, 32)
    assert batch["action"].shape == (16, 8, 16)


def test_uint8_frames_match_float_frames(store):
    f32 = PouringImageDataset(store, SHAPE_META)
    u8 = PouringImageDataset(store, SHAPE_META, rgb_dtype="uint8")
    a, b = f32[11]["obs"], u8[11]["obs"]
    for key in ("camera_0", "camera_2"):
        assert b[key].dtype == torch.uint8 and b[key].shape == a[key].shape
        torch.testing.assert_close(b[key].float() / 255.0, a[key], atol=1e-6, rtol=0)
    torch.testing.assert_close(a["robot_state"], b["robot_state"])
    # Through the dataset's normalizer both give the same float images.
    norm = u8.get_normalizer()
    torch.testing.assert_close(
        norm.normalize({"camera_0": b["camera_0"]})["camera_0"], a["camera_0"], atol=1e-6, rtol=0
    )
    with pytest.raises(ValueError, match="rgb_dtype"):
        PouringImageDataset(store, SHAPE_META, rgb_dtype="float16")


def test_residual_torque_representation(store):
    from diffpour.force.gravity import residual_torque

    meta = {
        "obs": {"joint_torque": {"shape": [14], "type": "low_dim"}},  # robot_state not an obs
        "action": {"shape": [16]},
    }
    raw = PouringImageDataset(store, meta)
    res = PouringImageDataset(store, meta, torque_representation="residual")
    rb = ReplayBuffer.open(store)
    expected = residual_torque(rb["robot_state"][:], rb["joint_torque"][:])
    got = res[3]["obs"]["joint_torque"].numpy()
    np.testing.assert_allclose(got, expected[[1, 2, 3]], rtol=1e-6, atol=1e-6)
    assert not np.allclose(got, raw[3]["obs"]["joint_torque"].numpy())
    # The normalizer is fitted on what the policy sees: the residual.
    fitted = res.get_normalizer()["joint_torque"].input_max.numpy()
    np.testing.assert_allclose(fitted, expected.max(0), rtol=1e-6)


def test_a_low_dim_batch_is_gathered_at_once_with_the_same_samples(store, monkeypatch):
    meta = {"obs": {k: SHAPE_META["obs"][k] for k in ("robot_state", "joint_torque")},
            "action": SHAPE_META["action"]}
    ds = PouringImageDataset(store, meta, torque_representation="residual")
    idx = [0, 5, len(ds) - 1, 17, 5]
    batch = ds.__getitems__(idx)
    for got, i in zip(batch, idx, strict=True):
        one = ds[i]
        torch.testing.assert_close(got["action"], one["action"], rtol=0, atol=0)
        assert got["obs"].keys() == one["obs"].keys()
        for key, value in one["obs"].items():
            torch.testing.assert_close(got["obs"][key], value, rtol=0, atol=0)
    # The DataLoader takes this path (no window is read alone): the per-sample batch.
    expected = torch.utils.data.default_collate([ds[i] for i in idx[:4]])
    monkeypatch.setattr(ds.sampler, "sample_sequence", lambda i: pytest.fail("one by one"))
    loader = torch.utils.data.DataLoader(ds, batch_size=4, sampler=idx[:4])
    loaded = next(iter(loader))
    torch.testing.assert_close(loaded["obs"]["joint_torque"], expected["obs"]["joint_torque"])
    torch.testing.assert_close(loaded["action"], expected["action"])
    # With cameras the windows are read one by one (same values as indexing).
    with_images = PouringImageDataset(store, SHAPE_META)
    images = with_images.__getitems__([2, 9])
    torch.testing.assert_close(images[1]["obs"]["camera_2"], with_images[9]["obs"]["camera_2"])
