"""The dataset schema (diffpour.common.schema) against the task configs and the collector."""

from pathlib import Path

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


def test_the_collector_records_the_simulators_step_keys():
    assert collect.STEP_KEYS_INT == schema.SIM_STEP_KEYS


def test_columns_follow_the_arm_order():
    assert schema.ACTION_NAMES[schema.joint_column("right", 1)] == "right_q1"
    assert schema.ACTION_NAMES[schema.gripper_column("left")] == "left_gripper"
    assert schema.ROBOT_STATE_NAMES[schema.GRIPPERS] == schema.GRIPPER_NAMES
    assert schema.TORQUE_NAMES[schema.arm_joint_slice("right")][-1] == "right_tau7"
    assert len(schema.ACTION_NAMES) == schema.ACTION_DIM == 16
    assert schema.wrench_force_slice("right") == slice(6, 9)
    with pytest.raises(ValueError, match="arm must be one of"):
        schema.arm_index("middle")
