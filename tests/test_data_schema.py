"""The dataset schema (diffpour.common.schema) against the task configs and the collector."""

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from diffpour.common import schema
from diffpour.sim import collect

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("task", ["sim_pouring", "kuka_pouring"])
def test_the_task_configs_give_the_schemas_dimensions(task):
    meta = OmegaConf.load(REPO / "conf" / "task" / f"{task}.yaml").shape_meta
    dims = {schema.ROBOT_STATE: schema.ROBOT_STATE_DIM, schema.JOINT_TORQUE: schema.N_ARM_JOINTS,
            schema.OBJECT_STATE: schema.OBJECT_STATE_DIM}
    for key, dim in dims.items():
        if key in meta.obs:
            assert list(meta.obs[key].shape) == [dim], key
    assert set(schema.CAMERAS) <= set(meta.obs)
    assert list(meta.action.shape) == [schema.ACTION_DIM]
    assert meta.action.joint_dims == schema.N_ARM_JOINTS


def test_the_collector_stacks_steps_into_the_schemas_keys_and_sizes():
    step = {
        schema.ROBOT_STATE: np.zeros(schema.ROBOT_STATE_DIM),
        schema.JOINT_TORQUE: np.zeros(schema.N_ARM_JOINTS),
        schema.EE_WRENCH: np.zeros(schema.EE_WRENCH_DIM),
        schema.ACTION: np.zeros(schema.ACTION_DIM),
        schema.COMMAND_OFFSET: np.zeros(schema.ACTION_DIM),
        schema.OBJECT_STATE: np.zeros(schema.OBJECT_STATE_DIM),
        schema.TIMESTAMP: 0.1,
        schema.CAMERAS[0]: np.zeros((4, 6, 3)),
        **{key: 1 for key in schema.SIM_STEP_KEYS},
    }
    data = collect.episode_arrays([step, step, step], cameras=schema.CAMERAS[:1])
    assert data[schema.ACTION].shape == (3, schema.ACTION_DIM)
    assert data[schema.OBJECT_STATE].shape == (3, schema.OBJECT_STATE_DIM)
    assert data[schema.CAMERAS[0]].dtype == np.uint8
    assert data[schema.TIMESTAMP].dtype == np.float64
    for key in schema.SIM_STEP_KEYS:
        assert data[key].dtype == np.int32, key


def test_columns_follow_the_arm_order():
    assert schema.ACTION_NAMES[schema.joint_column("right", 1)] == "right_q1"
    assert schema.ACTION_NAMES[schema.gripper_column("left")] == "left_gripper"
    assert schema.ROBOT_STATE_NAMES[schema.GRIPPERS] == schema.GRIPPER_NAMES
    assert schema.TORQUE_NAMES[schema.arm_joint_slice("right")][-1] == "right_tau7"
    assert len(schema.ACTION_NAMES) == schema.ACTION_DIM == 16
    assert schema.wrench_force_slice("right") == slice(6, 9)


def test_the_commands_sent_add_a_perturbed_demonstrations_offset():
    action = np.arange(2 * schema.ACTION_DIM, dtype=np.float32).reshape(2, -1)
    assert schema.commands_sent({schema.ACTION: action}) is action
    offset = np.full_like(action, 0.25)
    sent = schema.commands_sent({schema.ACTION: action, schema.COMMAND_OFFSET: offset})
    np.testing.assert_array_equal(sent, action + 0.25)
    assert schema.commands_sent({}) is None
    with pytest.raises(ValueError, match="arm must be one of"):
        schema.arm_index("middle")
