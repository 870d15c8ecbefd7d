"""Bags of two lbr_fri_ros2_stack arms launched under namespaces (the same joint names on both
arms, their LBRState on <ns>/lbr/state), and one-line errors for config mistakes."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.real_world.bags.conversion_spec import BagConfigError, ConversionSpec
from diffpour.real_world.bags.episode import read_episode
from diffpour.real_world.bags.synthetic import (
    LBR_GRIPPER_JOINT,
    LBR_JOINT_NAMES,
    commanded_positions,
    gripper_commands,
    joint_efforts,
    joint_positions,
    write_synthetic_bag,
)

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "conf" / "convert_bags.yaml"
LAYOUT = REPO / "conf" / "bag_layout" / "lbr_namespaced.yaml"
ARMS = ("left", "right")
GRIPPERS = {
    f"grippers.{arm}.{key}": value
    for arm in ARMS
    for key, value in (("topic", f"/{arm}/gripper/joint_states"), ("joint_name", LBR_GRIPPER_JOINT))
}


def namespaced_spec(**overrides) -> ConversionSpec:
    """The shipped config with the lbr_namespaced layout, as `bag_layout=lbr_namespaced`."""
    cfg = OmegaConf.merge(OmegaConf.load(CONFIG), OmegaConf.load(LAYOUT))
    for key, value in {**GRIPPERS, **overrides}.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return ConversionSpec.from_config(cfg)


def nearest(times: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    return np.abs(times[None, :] - ticks[:, None]).argmin(axis=1)


def check_namespaced_episode(episode: dict, truth) -> None:
    """Each arm's columns come from its own namespace's topics, sample nearest to the tick."""
    ticks = np.round(episode["timestamp"] * 1e9).astype(np.int64)
    assert len(ticks) == 30
    for k, arm in enumerate(ARMS):
        cols = slice(7 * k, 7 * k + 7)
        topic = f"/{arm}/lbr/joint_states"
        t = truth.seconds(topic)[nearest(truth.stamps[topic], ticks)]
        np.testing.assert_allclose(
            episode["robot_state"][:, cols], joint_positions(t)[:, cols], atol=1e-6
        )
        np.testing.assert_allclose(
            episode["joint_torque"][:, cols], joint_efforts(t)[:, cols], atol=2e-5
        )
        # LBRState has no header (its stamp is the controller's clock): aligned by record time.
        state = f"/{arm}/lbr/state"
        t = truth.seconds(state)[nearest(truth.record_times[state], ticks)]
        np.testing.assert_allclose(
            episode["external_torque"][:, cols], -joint_efforts(t)[:, cols], atol=2e-5
        )
        np.testing.assert_allclose(
            episode["action"][:, cols], commanded_positions(t)[:, cols], atol=1e-6
        )
        gripper = f"/{arm}/gripper/joint_states"
        t = truth.seconds(gripper)[nearest(truth.stamps[gripper], ticks)]
        np.testing.assert_allclose(
            episode["robot_state"][:, 14 + k], gripper_commands(t)[:, k], atol=1e-6
        )


@pytest.fixture(scope="module")
def lbr_bags(tmp_path_factory):
    """The same lab recorded twice: mcap (definitions embedded) and sqlite3 as on Humble
    (no definitions: LBRState is read with the project's definition)."""
    root = tmp_path_factory.mktemp("lbr")
    common = dict(lbr_namespaces=True, gripper_type="joint_state", with_wrench=False)
    return {
        "mcap": write_synthetic_bag(root / "mcap" / "pour", storage="mcap", seed=5, **common),
        "humble": write_synthetic_bag(
            root / "humble" / "pour",
            storage="sqlite3",
            embed_definitions=False,
            seed=6,
            **common,
        ),
    }


def test_namespaced_arms_with_the_same_joint_names_convert(lbr_bags, tmp_path):
    truth = lbr_bags["mcap"]
    episode = read_episode(truth.path, namespaced_spec())
    assert episode.action_source == "commanded"
    check_namespaced_episode(episode.data, truth)


def test_humble_bag_converts_on_the_command_line_with_the_layout(lbr_bags, tmp_path):
    truth = lbr_bags["humble"]
    out = tmp_path / "lab.zarr"
    overrides = [f"{key}={value}" for key, value in GRIPPERS.items()]
    result = run_cli(
        "bag_layout=lbr_namespaced", f"input={truth.path}", f"output={out}", *overrides
    )
    assert result.returncode == 0, result.stderr
    assert "1 converted (30 steps)" in result.stdout
    buffer = ReplayBuffer.open(out)
    check_namespaced_episode(buffer.get_episode(0), truth)
    stored = buffer.attrs["bag_conversion"]
    assert stored["joint_state_topics"] == {
        "left": "/left/lbr/joint_states",
        "right": "/right/lbr/joint_states",
    }
    assert stored["left_joint_names"] == list(LBR_JOINT_NAMES) == stored["right_joint_names"]


def test_shared_topics_cannot_hold_the_same_names_twice(lbr_bags):
    names = list(LBR_JOINT_NAMES)
    with pytest.raises(BagConfigError) as shared:
        namespaced_spec(**{"joint_states.topics": ["/left/lbr/joint_states"]})
    message = str(shared.value)
    assert "both arms list the joint names ['lbr_A1'," in message
    assert "joint_states.topics={left: TOPIC, right: TOPIC}" in message
    # An LBRState carries one arm's 7 torques: it cannot serve both arms as one topic.
    spec = namespaced_spec(**{"external_torque.topics": "/left/lbr/state"})
    with pytest.raises(BagConfigError, match="/left/lbr/state carries 7 values; expected 14"):
        read_episode(lbr_bags["mcap"].path, spec)
    # A name missing from its arm's topic: the message names the arm, the topic and its names.
    spec = namespaced_spec(**{"joint_states.right_joint_names": [*names[:6], "lbr_A8"]})
    with pytest.raises(BagConfigError) as missing:
        read_episode(lbr_bags["mcap"].path, spec)
    assert "right arm joint names ['lbr_A8'] not found" in str(missing.value)
    assert "/right/lbr/joint_states" in str(missing.value)


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (
            {"joint_states.topics": {"left": "/left/lbr/joint_states"}},
            "joint_states.topics: expected {left: TOPIC, right: TOPIC} with both arms, found "
            "{'left': '/left/lbr/joint_states'}",
        ),
        (
            {"joint_states.topics": {"left": "/a", "right": "lbr/joint_states"}},
            "joint_states.topics.right: expected a topic name starting with '/', found "
            "'lbr/joint_states'",
        ),
        (
            {"external_torque.topics": {"left": "/left/lbr/state", "right": "/left/lbr/state"}},
            "external_torque.topics: expected a different topic per arm, found /left/lbr/state "
            "for both",
        ),
        ({"rate_hz": "fast"}, "rate_hz: expected a number, found 'fast'"),
        ({"image_size": [240]}, "image_size: expected [height, width], found [240]"),
        ({"grippers.hold": "yes"}, "grippers.hold: expected true or false, found 'yes'"),
        (
            {"joint_states.left_joint_names": "lbr_A1"},
            "joint_states.left_joint_names: expected a list of 7 joint names, found 'lbr_A1'",
        ),
        (
            {"joint_states.joint_names": ["a"]},
            "joint_states: unknown key 'joint_names'; expected one of ['topics',",
        ),
        (
            {"grippers.left": {"topic": "/g", "joint": "x"}},
            "grippers.left: unknown key 'joint'; expected one of ['topic', 'joint_name']",
        ),
        ({"comanded": {"topics": "/x"}}, "unknown key 'comanded'"),
    ],
)
def test_config_mistakes_name_the_key_expected_and_found(overrides, expected):
    with pytest.raises(BagConfigError) as error:
        namespaced_spec(**overrides)
    message = str(error.value)
    assert expected in message and "\n" not in message


def run_cli(*overrides: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "diffpour.real_world.convert_bags", *overrides]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)


def test_command_line_mistakes_are_one_line_without_a_stack_trace(lbr_bags, tmp_path):
    bag = lbr_bags["mcap"].path
    out = tmp_path / "never.zarr"
    cases = [
        ((f"output={out}",), "input: missing; give input=PATH"),
        (
            (f"input={bag}", f"output={out}", "bag_layout=lbr_namespaced"),
            "grippers.left.topic: topic /left_gripper/command not in the bag",
        ),
    ]
    for overrides, expected in cases:
        result = run_cli(*overrides)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
        assert lines[0].startswith("convert_bags: error: ") and expected in lines[0], lines[0]
    assert not out.exists()
