"""The robot's own tool in the gravity model: config parsing, and the residual torque a dataset
of the kuka_pouring task computes with the task's ``tool`` setting."""

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from diffpour.common.config import instantiate
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
from diffpour.force.gravity import default_model, residual_torque, tool_model
from diffpour.force.tool import SIM_GRIPPER, Tool, parse_tools

REPO = Path(__file__).resolve().parents[1]
LAB_TOOL = {"mass": 1.7, "com": [0.01, -0.02, 0.09], "inertia": [0.004, 0.005, 0.003],
            "tcp": [0.0, 0.0, 0.2]}


def test_tool_config_is_parsed_per_arm():
    tools = parse_tools({"left": SIM_GRIPPER, "right": LAB_TOOL})
    assert tools["left"] == SIM_GRIPPER
    assert tools["right"] == Tool(1.7, (0.01, -0.02, 0.09), (0.004, 0.005, 0.003), (0.0, 0.0, 0.2))
    assert parse_tools({"left": None, "right": {"mass": 0.8}})["right"] == Tool(0.8)
    # one model per distinct setting; the simulator's grippers are the default model
    assert tool_model(None) is default_model()
    assert tool_model({"left": SIM_GRIPPER, "right": SIM_GRIPPER}) is default_model()
    assert tool_model(tools) is tool_model(parse_tools({"left": SIM_GRIPPER, "right": LAB_TOOL}))
    assert tool_model(tools).arms["right"].tool == tools["right"]


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ({"left": SIM_GRIPPER}, "tool: expected {left: TOOL, right: TOOL}"),
        ({"left": "robotiq", "right": None}, "tool.left: expected 'sim_gripper', null"),
        ({"left": None, "right": {"mass": 1.0, "centre": [0, 0, 0.1]}},
         "tool.right: expected the keys ['mass', 'com', 'inertia', 'tcp'] (mass required), "
         "found ['centre', 'mass']"),
        ({"left": None, "right": {"com": [0, 0, 0.1]}}, "(mass required)"),
        ({"left": {"mass": -0.5}, "right": None},
         "tool.left: tool mass: expected a finite value >= 0 [kg], found -0.5"),
        ({"left": {"mass": 1.0, "com": [0, 0.1]}, "right": None},
         "tool.left: tool com: expected (x, y, z) [m], found (0.0, 0.1)"),
        ({"left": {"mass": 1.0, "inertia": [0.001, 0.001, 0.01]}, "right": None},
         "tool.left: tool inertia: not a rigid body's"),
        ({"left": {"mass": 1.0, "inertia": [0.001, 0.001]}, "right": None},
         "tool.left: tool inertia: expected (ixx, iyy, izz) or"),
    ],
)
def test_bad_tool_settings_name_the_key(value, expected):
    with pytest.raises(ValueError) as error:
        parse_tools(value)
    assert expected in str(error.value)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("tool") / "pour.zarr"
    return write_synthetic_pouring_dataset(path, n_episodes=2, episode_length=20,
                                           image_shape=(12, 16), seed=3)


def test_kuka_pouring_dataset_uses_the_tasks_tool(store):
    GlobalHydra.instance().clear()
    overrides = ["task=kuka_pouring", "obs=multi_view_residual_torque", "+experiment=tiny",
                 f"task.dataset_path={store}", "task.image_shape=[3,12,16]",
                 "task.dataset.val_ratio=0",
                 "task.tool.left=null", f"task.tool.right={{mass: {LAB_TOOL['mass']}}}"]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("train_diffusion_unet_hybrid", overrides=overrides)
        default_cfg = compose("train_diffusion_unet_hybrid", overrides=overrides[:6])
    dataset = instantiate(cfg.task.dataset)
    rb = ReplayBuffer.open(store)
    state, torque = rb["robot_state"][:], rb["joint_torque"][:]
    tools = {"left": None, "right": Tool(LAB_TOOL["mass"])}
    expected = residual_torque(state, torque, tool_model(tools))
    got = dataset[5]["obs"]["joint_torque"].numpy()
    window = [3, 4, 5]  # n_obs_steps = 3, padded at the start
    np.testing.assert_allclose(got, expected[window], rtol=1e-6, atol=1e-5)
    # the task's default is the simulator's gripper, as the simulator and the server use
    assert dict(default_cfg.task.tool) == {"left": SIM_GRIPPER, "right": SIM_GRIPPER}
    simulated = instantiate(default_cfg.task.dataset)[5]["obs"]["joint_torque"].numpy()
    np.testing.assert_allclose(simulated, residual_torque(state, torque)[window], rtol=1e-6,
                               atol=1e-5)
    # a 1 kg tool more or less moves the shoulder torque by newton-metres
    assert np.abs(got - simulated)[:, 1].max() > 1.0
