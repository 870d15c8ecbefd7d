"""Turn one rosbag2 recording into one kuka_pouring episode (arrays on the target clock)."""

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffpour.common import schema
from diffpour.real_world.bags.cdr import CdrError
from diffpour.real_world.bags.conversion_spec import ConversionSpec, GripperSpec, JointTopics
from diffpour.real_world.bags.image_decode import (
    IMAGE_MSGTYPES,
    ImageDecodeError,
    decode_image,
    parse_image_message,
)
from diffpour.real_world.bags.joint_signals import (
    COMMANDED_POSITION,
    EXTERNAL_TORQUE,
    MEASURED_POSITION,
    MEASURED_TORQUE,
    gather_joints,
)
from diffpour.real_world.bags.reader import (
    FLOAT64,
    JOINT_STATE,
    WRENCH_STAMPED,
    BagConfigError,
    BagContentError,
    BagFile,
    TopicSamples,
)
from diffpour.real_world.bags.sync import nearest_indices, previous_indices, target_clock

GRIPPER_TYPES = (FLOAT64, JOINT_STATE)
COMMANDED_TYPES = tuple(COMMANDED_POSITION)
DECODE_THREADS = 2  # frames decoding at once, beside the thread reading the bag


@dataclass
class Episode:
    """One converted bag: dataset arrays of equal length plus how the action was made."""

    data: dict[str, np.ndarray]
    action_source: str
    start_time_ns: int

    @property
    def n_steps(self) -> int:
        return len(self.data["timestamp"])


def expected_topics(spec: ConversionSpec) -> list[tuple[str, str, tuple[str, ...]]]:
    """(topic, the config field naming it, accepted message types) of every required topic."""
    expected = _joint_topics(spec.joint_states, "joint_states.topics", tuple(MEASURED_POSITION))
    expected += [(t, f"cameras.{key}", IMAGE_MSGTYPES) for key, t in spec.cameras.items()]
    expected.append((spec.left_gripper.topic, "grippers.left.topic", GRIPPER_TYPES))
    expected.append((spec.right_gripper.topic, "grippers.right.topic", GRIPPER_TYPES))
    for side, topic in zip(schema.ARMS, spec.wrench_topics, strict=False):
        expected.append((topic, f"wrench.{side}", (WRENCH_STAMPED,)))
    expected += _joint_topics(
        spec.external_torque, "external_torque.topics", tuple(EXTERNAL_TORQUE)
    )
    if spec.action_source == "commanded":
        expected += _joint_topics(spec.commanded, "commanded.topics", COMMANDED_TYPES)
    return expected


def _joint_topics(source: JointTopics, key: str, accepted: tuple[str, ...]):
    return [(topic, name, accepted) for name, topic in source.keyed(key)]


def check_topics(bag: Path, topics: dict[str, str | None], spec: ConversionSpec) -> bool:
    """Raise BagConfigError listing every configured topic the bag lacks or types differently.

    Returns whether the bag's action comes from commanded joint positions.
    """
    problems = []
    for topic, key, accepted in expected_topics(spec):
        if topic not in topics:
            problems.append(f"{key}: topic {topic} not in the bag")
        elif topics[topic] not in accepted:
            problems.append(
                f"{key}: topic {topic} has type {topics[topic]}, expected one of {list(accepted)}"
            )
    use_commanded = spec.action_source == "commanded"
    if spec.action_source == "auto" and spec.commanded:
        use_commanded = all(topics.get(topic) in COMMANDED_TYPES for topic in spec.commanded.topics)
    if problems:
        raise BagConfigError(
            f"bag {bag}: " + "; ".join(problems) + f". The bag has topics: {_listing(topics)}"
        )
    return use_commanded


def _listing(topics: dict[str, str | None]) -> str:
    return ", ".join(f"{name} [{msgtype}]" for name, msgtype in sorted(topics.items()))


def read_episode(bag: Path, spec: ConversionSpec) -> Episode:
    """Read, align and decode one bag.

    Raises BagConfigError when the config does not fit the bag, and BagContentError or
    SyncGapError (or a reader error) when this bag cannot become an episode.
    """
    with BagFile(bag) as bag_file:
        use_commanded = check_topics(bag, bag_file.topics, spec)
        lowdim_topics = [
            *spec.joint_states.topics,
            spec.left_gripper.topic,
            spec.right_gripper.topic,
            *spec.wrench_topics,
            *spec.external_torque.topics,
            *(spec.commanded.topics if use_commanded else ()),
        ]
        samples = bag_file.read_topics([*lowdim_topics, *spec.cameras.values()])
        clocked = set(samples)
        if spec.gripper_hold:  # held commands may start late; they do not bound the clock
            clocked -= {spec.left_gripper.topic, spec.right_gripper.topic}
        ticks = target_clock({t: samples[t].stamps for t in clocked}, spec.rate_hz)
        if len(ticks) < 2:
            raise BagContentError(
                f"the streams overlap for only {len(ticks)} tick(s) at {spec.rate_hz} Hz; "
                "expected at least 2"
            )
        data = _lowdim_fields(bag, spec, samples, ticks, use_commanded)
        data.update(_camera_frames(bag_file, spec, samples, ticks))
    for key, values in data.items():
        # Only float fields can hold NaN or Inf (the uint8 frames are skipped, not scanned).
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            raise BagContentError(f"non-finite values (NaN or Inf) in {key}")
    action_source = "commanded" if use_commanded else "next_measured"
    return Episode(data=data, action_source=action_source, start_time_ns=int(ticks[0]))


def _lowdim_fields(
    bag: Path,
    spec: ConversionSpec,
    samples: dict[str, TopicSamples],
    ticks: np.ndarray,
    use_commanded: bool,
) -> dict[str, np.ndarray]:
    gap = spec.max_gap_s

    def joints(source: JointTopics, key: str, fields: dict[str, str]) -> np.ndarray:
        return gather_joints(bag, key, source, samples, spec, fields, ticks)

    positions = joints(spec.joint_states, "joint_states.topics", MEASURED_POSITION)
    torques = joints(spec.joint_states, "joint_states.topics", MEASURED_TORQUE)
    grippers = np.stack(
        [
            _gripper_values(bag, spec, gripper, samples[gripper.topic], ticks)
            for gripper in (spec.left_gripper, spec.right_gripper)
        ],
        axis=1,
    )
    robot_state = np.concatenate([positions, grippers], axis=1)
    if use_commanded:
        commanded = joints(spec.commanded, "commanded.topics", COMMANDED_POSITION)
        action = np.concatenate([commanded, grippers], axis=1)
    else:
        # Without recorded commands the target of step t is where the robot is at t + 1.
        action = np.concatenate([robot_state[1:], robot_state[-1:]], axis=0)
    data = {
        schema.ROBOT_STATE: robot_state.astype(np.float32),
        schema.JOINT_TORQUE: torques.astype(np.float32),
        schema.ACTION: action.astype(np.float32),
        schema.TIMESTAMP: ticks.astype(np.float64) / 1e9,
    }
    if spec.wrench_topics:
        wrenches = [
            samples[topic].fields["wrench"][
                nearest_indices(samples[topic].stamps, ticks, gap, topic)
            ]
            for topic in spec.wrench_topics
        ]
        data[schema.EE_WRENCH] = np.concatenate(wrenches, axis=1).astype(np.float32)
    if spec.external_torque:
        external = joints(spec.external_torque, "external_torque.topics", EXTERNAL_TORQUE)
        data[schema.EXTERNAL_TORQUE] = external.astype(np.float32)
    return data


def _gripper_values(
    bag: Path,
    spec: ConversionSpec,
    gripper: GripperSpec,
    samples: TopicSamples,
    ticks: np.ndarray,
) -> np.ndarray:
    """Gripper command per tick, mapped to 0 (open) .. 1 (closed)."""
    if samples.msgtype == JOINT_STATE:
        column = 0
        if gripper.joint_name is not None:
            if gripper.joint_name not in samples.names:
                raise BagConfigError(
                    f"bag {bag}: {samples.topic}: gripper joint {gripper.joint_name!r} not found; "
                    f"found {list(samples.names)}"
                )
            column = samples.names.index(gripper.joint_name)
        positions = samples.fields["position"]
        if positions.shape[1] <= column:
            raise BagContentError(f"{samples.topic}: gripper JointState carries no position")
        raw = positions[:, column]
    else:
        raw = samples.fields["data"][:, 0]
    select = previous_indices if spec.gripper_hold else nearest_indices
    gap = None if spec.gripper_hold else spec.max_gap_s
    values = raw[select(samples.stamps, ticks, gap, samples.topic)]
    span = spec.gripper_closed_value - spec.gripper_open_value
    return (values - spec.gripper_open_value) / span


def _camera_frames(
    bag_file: BagFile, spec: ConversionSpec, samples: dict[str, TopicSamples], ticks: np.ndarray
) -> dict[str, np.ndarray]:
    """Decode only the frames nearest to the ticks, in one more read of the image topics."""
    height, width = spec.image_size
    frames = {key: np.zeros((len(ticks), height, width, 3), np.uint8) for key in spec.cameras}
    wanted = _wanted_frames(spec, samples, ticks)
    keys = {topic: set(targets) for topic, targets in wanted.items()}
    # cv2 releases the GIL while it decodes, so frames decode while the bag is read on.
    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        pending: deque[Future] = deque()
        for topic, msgtype, message_key, raw in bag_file.iter_images(keys):
            targets = wanted[topic].pop(message_key, None)
            if targets is None:
                continue  # the same message recorded twice
            job = pool.submit(_decode_frame, topic, msgtype, raw, spec.image_size, frames, targets)
            pending.append(job)
            if len(pending) > 2 * DECODE_THREADS:  # bounds the messages held in memory
                pending.popleft().result()
            if not any(wanted.values()):
                break  # the rest of the bag holds no wanted frame
        for job in pending:
            job.result()
    for topic, left in wanted.items():
        if left:
            raise BagContentError(
                f"{topic}: {len(left)} selected frames were not found when the bag was read again"
            )
    return frames


def _wanted_frames(
    spec: ConversionSpec, samples: dict[str, TopicSamples], ticks: np.ndarray
) -> dict[str, dict[tuple[int, int], list[tuple[str, int]]]]:
    """Image topic → message key → every (camera, tick) that shows this frame."""
    wanted: dict[str, dict[tuple[int, int], list[tuple[str, int]]]] = {}
    for key, topic in spec.cameras.items():
        rows = nearest_indices(samples[topic].stamps, ticks, spec.max_gap_s, topic)
        by_key = wanted.setdefault(topic, {})
        for tick, row in enumerate(rows):
            by_key.setdefault(samples[topic].keys[row], []).append((key, tick))
    return wanted


def _decode_frame(
    topic: str,
    msgtype: str,
    raw: bytes,
    size: tuple[int, int],
    frames: dict[str, np.ndarray],
    targets: list[tuple[str, int]],
) -> None:
    """Decode one serialized image once, into every (camera, tick) of ``targets``."""
    try:
        image = decode_image(parse_image_message(raw, msgtype), msgtype, size)
    except (CdrError, ImageDecodeError) as err:
        raise BagContentError(f"{topic}: {err}") from None
    for key, tick in targets:
        frames[key][tick] = image
