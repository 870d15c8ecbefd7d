"""Per-joint signals of both arms (positions, torques, commands) gathered from their topics.

A signal's topics are shared by the arms or one per arm (:class:`JointTopics`). Messages with
joint names (sensor_msgs/JointState) are matched by name; messages without them
(std_msgs/Float64MultiArray, the lbr stack's LBRState) by position: 7 values for one arm, or
14 (left, then right) for both on one topic.
"""

from collections.abc import Mapping, Sequence

import numpy as np

from diffpour.common.schema import ARMS, JOINTS_PER_ARM, N_ARM_JOINTS
from diffpour.real_world.bags.conversion_spec import ConversionSpec, JointTopics
from diffpour.real_world.bags.reader import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    BagConfigError,
    BagContentError,
    TopicSamples,
)
from diffpour.real_world.bags.ros_types import LBR_STATE
from diffpour.real_world.bags.sync import nearest_indices

# Signal -> {message type: the field that carries it}; the keys are the accepted types.
MEASURED_POSITION = {JOINT_STATE: "position"}
MEASURED_TORQUE = {JOINT_STATE: "effort"}
EXTERNAL_TORQUE = {JOINT_STATE: "effort", LBR_STATE: "external_torque"}
COMMANDED_POSITION = {
    JOINT_STATE: "position",
    FLOAT64_MULTI_ARRAY: "data",
    LBR_STATE: "commanded_joint_position",
}

Column = tuple[TopicSamples, int]  # where one joint's value is: a topic and a column in it


def gather_joints(
    bag,
    key: str,
    source: JointTopics,
    samples: Mapping[str, TopicSamples],
    spec: ConversionSpec,
    fields: Mapping[str, str],
    ticks: np.ndarray,
) -> np.ndarray:
    """(ticks, 14) values of the left then the right arm's joints (each in config order).

    ``key`` is the config key that names ``source`` (for messages).
    """
    out = np.empty((len(ticks), N_ARM_JOINTS), dtype=np.float64)
    rows: dict[str, np.ndarray] = {}  # nearest message per tick, once per topic
    for index, arm in enumerate(ARMS):
        topic_samples = [samples[topic] for topic in source.for_arm(arm)]
        named = [s for s in topic_samples if s.msgtype == JOINT_STATE]
        if named and len(named) != len(topic_samples):
            raise BagConfigError(
                f"bag {bag}: {key}: expected topics of one kind, with joint names "
                f"(JointState) or without; found "
                f"{[(s.topic, s.msgtype) for s in topic_samples]}"
            )
        if named:
            columns = _by_name(bag, key, source, arm, topic_samples, spec, fields)
        else:
            columns = _by_position(bag, key, source, arm, topic_samples, fields)
        for joint, (found, column) in enumerate(columns):
            if found.topic not in rows:
                rows[found.topic] = nearest_indices(
                    found.stamps, ticks, spec.max_gap_s, found.topic
                )
            out[:, index * JOINTS_PER_ARM + joint] = found.fields[fields[found.msgtype]][
                rows[found.topic], column
            ]
    return out


def _by_name(
    bag,
    key: str,
    source: JointTopics,
    arm: str,
    topic_samples: Sequence[TopicSamples],
    spec: ConversionSpec,
    fields: Mapping[str, str],
) -> list[Column]:
    names = spec.arm_joint_names(arm)
    if not source.per_arm:
        shared = set(spec.left_joint_names) & set(spec.right_joint_names)
        if shared:
            raise BagConfigError(
                f"bag {bag}: {key}: both arms list the joint names {sorted(shared)}, which "
                f"the shared topics {list(source.topics)} cannot tell apart; give one topic "
                f"per arm, {key}={{left: TOPIC, right: TOPIC}}"
            )
    columns: dict[str, Column] = {}
    for samples in topic_samples:
        for column, name in enumerate(samples.names):
            if name not in names:
                continue
            if name in columns:
                raise BagConfigError(
                    f"bag {bag}: {key}: joint {name!r} of the {arm} arm is published on both "
                    f"{columns[name][0].topic} and {samples.topic}"
                )
            columns[name] = (samples, column)
    missing = [name for name in names if name not in columns]
    if missing:
        found = {s.topic: list(s.names) for s in topic_samples}
        raise BagConfigError(
            f"bag {bag}: {key}: {arm} arm joint names {missing} not found. Expected "
            f"joint_states.{arm}_joint_names {list(names)}; found {found}"
        )
    for samples in {id(s): s for s, _ in columns.values()}.values():
        width = samples.fields[fields[samples.msgtype]].shape[1]
        if width != len(samples.names):
            raise BagContentError(
                f"{samples.topic}: {fields[samples.msgtype]} has {width} values per message "
                f"for {len(samples.names)} joint names"
            )
    return [columns[name] for name in names]


def _by_position(
    bag,
    key: str,
    source: JointTopics,
    arm: str,
    topic_samples: Sequence[TopicSamples],
    fields: Mapping[str, str],
) -> list[Column]:
    index = ARMS.index(arm)
    if source.per_arm:
        samples, offset, width_ok = topic_samples[0], 0, JOINTS_PER_ARM
        expected = f"{JOINTS_PER_ARM} for the {arm} arm"
    elif len(topic_samples) in (1, 2):
        # One topic with both arms, or a list of two: left, then right.
        two = len(topic_samples) == 2
        samples = topic_samples[index if two else 0]
        offset = 0 if two else index * JOINTS_PER_ARM
        width_ok = JOINTS_PER_ARM if two else N_ARM_JOINTS
        expected = f"{N_ARM_JOINTS} on one topic or {JOINTS_PER_ARM} on each of two"
    else:
        raise BagConfigError(
            f"bag {bag}: {key}: topics without joint names need one topic for both arms or "
            f"one per arm; found {len(topic_samples)}: {[s.topic for s in topic_samples]}"
        )
    width = samples.fields[fields[samples.msgtype]].shape[1]
    if width != width_ok:
        raise BagConfigError(
            f"bag {bag}: {key}: {samples.topic} carries {width} values; expected {expected}"
        )
    return [(samples, offset + joint) for joint in range(JOINTS_PER_ARM)]
