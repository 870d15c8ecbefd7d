"""ROS 2 bags (sqlite3 and mcap, written with rosbags) → kuka_pouring replay buffer."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.real_world.bags.conversion_spec import ConversionSpec
from diffpour.real_world.bags.convert import CONVERTED_KEY, PENDING_KEY, convert_bags
from diffpour.real_world.bags.episode import read_episode
from diffpour.real_world.bags.reader import BagConfigError
from diffpour.real_world.bags.synthetic import (
    camera_green,
    commanded_positions,
    frame_level,
    gripper_commands,
    joint_efforts,
    joint_positions,
    wrenches,
    write_synthetic_bag,
)

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "conf" / "convert_bags.yaml"
COMMANDED = "/lbr/command/joint_states"
PER_ARM = {
    "joint_states.topics": ["/left/joint_states", "/right/joint_states"],
    "grippers.left.joint_name": "left_gripper",
    "grippers.right.joint_name": "right_gripper",
    "external_torque.topics": ["/lbr/external_torque"],
    "action_source": "commanded",
}


def make_spec(**overrides) -> ConversionSpec:
    """The shipped config with the wrench and commanded topics of the test recordings."""
    cfg = OmegaConf.load(CONFIG)
    cfg.wrench = {"left": "/left/wrench", "right": "/right/wrench"}
    cfg.commanded.topics = [COMMANDED]
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return ConversionSpec.from_config(cfg)


def nearest(times: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Brute-force nearest sample per tick, independent of the converter's search."""
    return np.abs(times[None, :] - ticks[:, None]).argmin(axis=1)


def data_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """Three 3 s recordings: both storage formats, raw and compressed images, two layouts."""
    root = tmp_path_factory.mktemp("bags")
    truths = {
        "sqlite": write_synthetic_bag(
            root / "lab" / "pour_sqlite", storage="sqlite3", image_formats="rgb8", seed=1
        ),
        "mcap": write_synthetic_bag(
            root / "lab" / "pour_mcap",
            storage="mcap",
            image_formats=["jpeg", "png", "bgr8"],
            commanded_rate_hz=None,  # no commands recorded: the action is the next state
            joint_rate_hz=150.0,
            start_time_s=1_700_000_100.0,
            seed=2,
        ),
        "per_arm": write_synthetic_bag(
            root / "per_arm" / "pour_per_arm",
            storage="mcap",
            image_formats=["png", "jpeg", "rgb8"],
            per_arm_joint_states=True,
            gripper_type="joint_state",
            external_torque=True,
            seed=3,
        ),
    }
    return root, truths


def check_episode(episode: dict, truth, *, commanded: bool, header_grippers: bool, lossy=()):
    """Every field shows the sample nearest to its tick, found from what was written.

    ``lossy``: cameras that went through JPEG (a frame differs from its neighbours by 9
    levels, so a tolerance of 6 still tells frames apart).
    """
    ticks = np.round(episode["timestamp"] * 1e9).astype(np.int64)
    n = len(ticks)
    assert n == 30  # 3 s at 10 Hz
    # The clock starts at the latest first sample of all streams, 0.1 s apart.
    clocks = dict(truth.stamps)
    if not header_grippers:  # std_msgs/Float64 has no header: its record time is its stamp
        for side in ("left", "right"):
            clocks[f"/{side}_gripper/command"] = truth.record_times[f"/{side}_gripper/command"]
    first = max(int(stamps[0]) for stamps in clocks.values())
    assert abs(int(ticks[0]) - first) < 1_000
    np.testing.assert_allclose(np.diff(episode["timestamp"]), 0.1, atol=1e-6)

    q, tau = np.zeros((n, 14)), np.zeros((n, 14))
    for topic, columns in (
        ("/lbr/joint_states", slice(0, 14)),
        ("/left/joint_states", slice(0, 7)),
        ("/right/joint_states", slice(7, 14)),
    ):
        if topic in truth.stamps:
            t = truth.seconds(topic)[nearest(truth.stamps[topic], ticks)]
            q[:, columns] = joint_positions(t)[:, columns]
            tau[:, columns] = joint_efforts(t)[:, columns]
    np.testing.assert_allclose(episode["robot_state"][:, :14], q, atol=1e-6)
    # Efforts carry their own sample time, so this checks the alignment directly.
    np.testing.assert_allclose(episode["joint_torque"], tau, atol=2e-5)
    since_start = (ticks - truth.start_ns) / 1e9
    assert np.abs(episode["joint_torque"][:, 0] - since_start).max() < 0.006

    grippers = np.zeros((n, 2))
    for k, side in enumerate(("left", "right")):
        topic = f"/{side}_gripper/command"
        rows = nearest(clocks[topic], ticks)
        grippers[:, k] = gripper_commands(truth.seconds(topic))[rows, k]
    np.testing.assert_allclose(episode["robot_state"][:, 14:], grippers, atol=1e-6)

    wrench = np.zeros((n, 12))
    for k, side in enumerate(("left", "right")):
        topic = f"/{side}/wrench"
        t = truth.seconds(topic)[nearest(truth.stamps[topic], ticks)]
        wrench[:, 6 * k : 6 * k + 6] = wrenches(t)[:, 6 * k : 6 * k + 6]
    np.testing.assert_allclose(episode["ee_wrench"], wrench, atol=2e-4)

    if commanded:
        t = truth.seconds(COMMANDED)[nearest(truth.stamps[COMMANDED], ticks)]
        np.testing.assert_allclose(episode["action"][:, :14], commanded_positions(t), atol=1e-6)
        np.testing.assert_allclose(episode["action"][:, 14:], grippers, atol=1e-6)
    else:
        np.testing.assert_array_equal(episode["action"][:-1], episode["robot_state"][1:])
        np.testing.assert_array_equal(episode["action"][-1], episode["robot_state"][-1])

    for number, (key, topic) in enumerate(truth.camera_topics.items()):
        frames = episode[key].astype(int)
        assert episode[key].shape == (n, 240, 320, 3) and episode[key].dtype == np.uint8
        level = frame_level(nearest(truth.stamps[topic], ticks))[:, None, None]
        tolerance = 6 if key in lossy else 0  # away from the pattern's edge
        left, right = frames[:, 60:180, 20:100], frames[:, 60:180, 220:300]
        assert np.abs(left[..., 0] - level).max() <= tolerance, key
        assert np.abs(right[..., 0] - (255 - level)).max() <= tolerance, key
        for half in (left, right):
            assert np.abs(half[..., 1] - camera_green(number)).max() <= tolerance, key


def test_both_storage_formats_convert_with_aligned_fields(bags, tmp_path):
    root, truths = bags
    out = tmp_path / "ds.zarr"
    summary = convert_bags(root / "lab", out, make_spec(), progress=False)
    assert not summary.skipped
    assert [(r["name"], r["action_source"]) for r in summary.converted] == [
        ("pour_mcap", "next_measured"),
        ("pour_sqlite", "commanded"),
    ]
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 2 and list(buffer.episode_lengths) == [30, 30]
    found = {key: (buffer[key].dtype, tuple(buffer[key].shape[1:])) for key in buffer.keys()}
    assert found == {
        "camera_0": (np.uint8, (240, 320, 3)),
        "camera_1": (np.uint8, (240, 320, 3)),
        "camera_2": (np.uint8, (240, 320, 3)),
        "robot_state": (np.float32, (16,)),
        "joint_torque": (np.float32, (14,)),
        "action": (np.float32, (16,)),
        "ee_wrench": (np.float32, (12,)),
        "timestamp": (np.float64, ()),
    }
    cameras = ("camera_0", "camera_1", "camera_2")  # the dataset stores frames as JPEG
    mcap, sqlite = buffer.get_episode(0), buffer.get_episode(1)
    check_episode(mcap, truths["mcap"], commanded=False, header_grippers=False, lossy=cameras)
    check_episode(sqlite, truths["sqlite"], commanded=True, header_grippers=False, lossy=cameras)
    # Before storage the raw (rgb8, bgr8) and png frames come out of the bag exact.
    for name, lossy in (("mcap", ("camera_0",)), ("sqlite", ())):
        episode = read_episode(root / "lab" / f"pour_{name}", make_spec())
        check_episode(
            episode.data,
            truths[name],
            commanded=name == "sqlite",
            header_grippers=False,
            lossy=lossy,
        )
        stored = mcap if name == "mcap" else sqlite
        for key in ("robot_state", "joint_torque", "action", "ee_wrench", "timestamp"):
            np.testing.assert_array_equal(stored[key], episode.data[key])


def test_per_arm_topics_joint_state_grippers_and_external_torque(bags, tmp_path):
    root, truths = bags
    out = tmp_path / "ds.zarr"
    summary = convert_bags(root / "per_arm", out, make_spec(**PER_ARM), progress=False)
    assert [r["action_source"] for r in summary.converted] == ["commanded"]
    episode = ReplayBuffer.open(out).get_episode(0)
    truth = truths["per_arm"]
    cameras = ("camera_0", "camera_1", "camera_2")
    check_episode(episode, truth, commanded=True, header_grippers=True, lossy=cameras)
    ticks = np.round(episode["timestamp"] * 1e9).astype(np.int64)
    topic = "/lbr/external_torque"
    t = truth.seconds(topic)[nearest(truth.stamps[topic], ticks)]
    np.testing.assert_allclose(episode["external_torque"], -joint_efforts(t), atol=2e-5)


def test_commanded_positions_from_a_float64_multi_array(tmp_path):
    topic = "/lbr/command/joint_position"
    bag = write_synthetic_bag(tmp_path / "array_cmd", commanded_type="float64_multi_array", seed=4)
    spec = make_spec(**{"commanded.topics": [topic], "action_source": "commanded"})
    episode = read_episode(bag.path, spec)
    assert episode.action_source == "commanded"
    ticks = np.round(episode.data["timestamp"] * 1e9).astype(np.int64)
    # Float64MultiArray has no header: the converter aligns it by its bag record time.
    t = bag.seconds(topic)[nearest(bag.record_times[topic], ticks)]
    np.testing.assert_allclose(episode.data["action"][:, :14], commanded_positions(t), atol=1e-6)
    with pytest.raises(BagConfigError, match="carries 14 values; expected 14 on one topic"):
        read_episode(bag.path, make_spec(**{"commanded.topics": [topic, topic]}))


def test_reconverting_adds_nothing_and_new_bags_append(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "ds.zarr"
    spec = make_spec()
    assert len(convert_bags(root / "lab" / "pour_sqlite", out, spec, progress=False).converted)
    first = ReplayBuffer.open(out).get_episode(0)

    # A renamed copy of the same recording is recognised by its content.
    copy = tmp_path / "inbox" / "renamed_copy"
    shutil.copytree(root / "lab" / "pour_sqlite", copy)
    again = convert_bags(copy, out, spec, progress=False)
    assert not again.converted and again.already_converted == [str(copy)]

    grown = convert_bags([root / "lab", copy], out, spec, progress=False)
    assert [r["name"] for r in grown.converted] == ["pour_mcap"]
    assert len(grown.already_converted) == 2
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 2
    assert [r["name"] for r in buffer.attrs[CONVERTED_KEY]] == ["pour_sqlite", "pour_mcap"]
    for key, values in buffer.get_episode(0).items():
        np.testing.assert_array_equal(values, first[key])

    steps = buffer.n_steps
    assert not convert_bags(root / "lab", out, spec, progress=False).converted
    assert ReplayBuffer.open(out).n_steps == steps


def test_gaps_and_corrupt_bags_are_reported_and_skipped(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "ds.zarr"
    spec = make_spec()
    convert_bags(root / "lab" / "pour_sqlite", out, spec, progress=False)
    before = ReplayBuffer.open(out).get_episode(0)

    inbox = tmp_path / "inbox"
    write_synthetic_bag(inbox / "a_good", storage="mcap", seed=10)
    write_synthetic_bag(
        inbox / "b_joint_gap",
        storage="sqlite3",
        seed=11,
        drop={"/lbr/joint_states": [(1.0, 1.4)]},
    )
    write_synthetic_bag(
        inbox / "c_camera_gap",
        storage="mcap",
        seed=12,
        drop={"/camera_left/color/image_raw": [(2.0, 2.5)]},
    )
    for name, storage in (("d_truncated_sqlite", "sqlite3"), ("e_truncated_mcap", "mcap")):
        write_synthetic_bag(inbox / name, storage=storage, seed=13)
        path = data_file(inbox / name)
        os.truncate(path, path.stat().st_size * 2 // 3)  # as if the recorder died
    write_synthetic_bag(inbox / "f_missing_storage", storage="sqlite3", seed=14)
    data_file(inbox / "f_missing_storage").unlink()

    summary = convert_bags(inbox, out, spec, progress=False)
    assert [r["name"] for r in summary.converted] == ["a_good"]
    reasons = {Path(name).name: reason for name, reason in summary.skipped}
    assert sorted(reasons) == [
        "b_joint_gap",
        "c_camera_gap",
        "d_truncated_sqlite",
        "e_truncated_mcap",
        "f_missing_storage",
    ]
    assert "/lbr/joint_states" in reasons["b_joint_gap"] and "max_gap_s" in reasons["b_joint_gap"]
    assert "/camera_left/color/image_raw" in reasons["c_camera_gap"]
    assert "malformed" in reasons["d_truncated_sqlite"]
    assert "SKIPPED" in summary.report() and "e_truncated_mcap" in summary.report()

    buffer = ReplayBuffer.open(out)  # still a valid store, nothing lost
    assert buffer.n_episodes == 2 and buffer.n_steps == 60
    for key, values in buffer.get_episode(0).items():
        np.testing.assert_array_equal(values, before[key])
    # Skipped bags are not recorded, so they are tried again next time.
    assert len(buffer.attrs[CONVERTED_KEY]) == 2
    assert len(convert_bags(inbox, out, spec, progress=False).skipped) == 5


def test_sparse_gripper_commands_need_hold(tmp_path):
    # A gripper driver that publishes at 2 Hz leaves 0.5 s between commands.
    bag = write_synthetic_bag(tmp_path / "sparse", gripper_rate_hz=2.0, seed=20)
    out = tmp_path / "ds.zarr"
    summary = convert_bags(bag.path, out, make_spec(), progress=False)
    assert not summary.converted and "/left_gripper/command" in summary.skipped[0][1]
    summary = convert_bags(bag.path, out, make_spec(**{"grippers.hold": True}), progress=False)
    assert len(summary.converted) == 1
    episode = ReplayBuffer.open(out).get_episode(0)
    ticks = np.round(episode["timestamp"] * 1e9).astype(np.int64)
    topic = "/left_gripper/command"
    held = np.searchsorted(bag.record_times[topic], ticks, side="right") - 1
    expected = gripper_commands(bag.seconds(topic))[np.maximum(held, 0), 0]
    np.testing.assert_allclose(episode["robot_state"][:, 14], expected, atol=1e-6)


def test_config_errors_name_bag_topic_expected_and_found(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "ds.zarr"
    bag = root / "lab" / "pour_sqlite"
    names = [f"left_joint_{i}" for i in range(1, 8)]
    with pytest.raises(BagConfigError) as wrong_names:
        convert_bags(bag, out, make_spec(**{"joint_states.left_joint_names": names}))
    message = str(wrong_names.value)
    assert str(bag) in message and "left_joint_1" in message and "left_A1" in message
    assert "/lbr/joint_states" in message

    with pytest.raises(BagConfigError) as wrong_topic:
        convert_bags(bag, out, make_spec(**{"cameras.camera_1": "/wrist_cam/image"}))
    message = str(wrong_topic.value)
    assert str(bag) in message and "cameras.camera_1" in message
    assert "/wrist_cam/image" in message and "/camera_left/color/image_raw" in message

    with pytest.raises(BagConfigError, match="grippers.left.topic: topic /left/wrench has type"):
        convert_bags(bag, out, make_spec(**{"grippers.left.topic": "/left/wrench"}))
    with pytest.raises(ValueError, match="expected 7 distinct names"):
        make_spec(**{"joint_states.right_joint_names": ["a", "b"]})
    assert not out.exists()  # nothing was written


def test_interrupted_bookkeeping_is_settled_on_the_next_run(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "ds.zarr"
    spec = make_spec()
    convert_bags(root / "lab" / "pour_sqlite", out, spec, progress=False)
    buffer = ReplayBuffer.open(out, mode="a")
    # As if the run died after the episode was committed but before its record was written.
    (record,) = buffer.attrs[CONVERTED_KEY]
    buffer.attrs[PENDING_KEY] = record
    buffer.attrs[CONVERTED_KEY] = []
    summary = convert_bags(root / "lab" / "pour_sqlite", out, spec, progress=False)
    assert not summary.converted and len(summary.already_converted) == 1
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 1 and buffer.attrs[CONVERTED_KEY] == [record]
    assert not buffer.attrs[PENDING_KEY]


def test_a_dataset_of_other_shapes_is_refused(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "ds.zarr"
    convert_bags(root / "lab" / "pour_sqlite", out, make_spec(), progress=False)
    with pytest.raises(ValueError, match=r"camera_0 has per-step shape \(240, 320, 3\)"):
        convert_bags(root / "lab" / "pour_mcap", out, make_spec(image_size=[120, 160]))
    with pytest.raises(ValueError, match="converted at rate_hz=10.0, this run uses rate_hz=5.0"):
        convert_bags(root / "lab" / "pour_mcap", out, make_spec(rate_hz=5.0))
    assert ReplayBuffer.open(out).n_episodes == 1


def test_command_line_converts_and_passes_the_dataset_checks(bags, tmp_path):
    root, _ = bags
    out = tmp_path / "cli.zarr"
    command = [
        sys.executable,
        "-m",
        "diffpour.real_world.convert_bags",
        f"input={root / 'lab'}",
        f"output={out}",
        "wrench.left=/left/wrench",
        "wrench.right=/right/wrench",
    ]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "2 converted (60 steps)" in result.stdout
    assert not (tmp_path / "outputs").exists()  # Hydra leaves no run folder behind

    from diffpour.dataset.pouring_image_dataset import PouringImageDataset

    shape_meta = {
        "obs": {
            "camera_0": {"shape": [3, 240, 320], "type": "rgb"},
            "camera_1": {"shape": [3, 240, 320], "type": "rgb"},
            "camera_2": {"shape": [3, 240, 320], "type": "rgb"},
            "robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"},
        },
        "action": {"shape": [16]},
    }
    dataset = PouringImageDataset(str(out), shape_meta, horizon=8, n_obs_steps=3)
    sample = dataset[0]
    assert tuple(sample["obs"]["camera_2"].shape) == (3, 3, 240, 320)
    assert tuple(sample["action"].shape) == (8, 16)
    assert float(sample["obs"]["camera_0"].max()) <= 1.0
