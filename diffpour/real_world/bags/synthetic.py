"""Write rosbag2 recordings shaped like the lab's (for tests, benchmarks and trying the tools).

Every signal encodes the time it was sampled at, so a conversion's alignment can be
verified: joint positions and gripper commands are known smooth functions of time, joint
efforts carry the sample time itself, and each camera frame's colour encodes its frame
number. Rates jitter like real drivers; header stamps and bag record times differ by a
small transport delay.
"""

import sqlite3
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from diffpour.common.schema import (
    ARMS,
    EE_WRENCH_DIM,
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    arm_joint_slice,
    wrench_slice,
)
from diffpour.real_world.bags.ros_types import LBR_STATE, typestore

LEFT_JOINT_NAMES = tuple(f"left_A{i}" for i in range(1, JOINTS_PER_ARM + 1))
RIGHT_JOINT_NAMES = tuple(f"right_A{i}" for i in range(1, JOINTS_PER_ARM + 1))
LBR_JOINT_NAMES = tuple(f"lbr_A{i}" for i in range(1, JOINTS_PER_ARM + 1))  # each namespaced arm
LBR_GRIPPER_JOINT = "gripper"  # the joint name of both namespaced grippers
CONTROLLER_CLOCK_OFFSET_S = -1_600_000_000.0  # the KUKA controller's clock against ROS time
DEFAULT_CAMERA_TOPICS = {
    "camera_0": "/camera_top/color/image_raw",
    "camera_1": "/camera_left/color/image_raw",
    "camera_2": "/camera_right/color/image_raw",
}
IMAGE_FORMATS = ("rgb8", "bgr8", "jpeg", "png")
_STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


def joint_positions(t: np.ndarray) -> np.ndarray:
    """Joint angles [rad] of the 14 joints at ``t`` seconds after the recording starts."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    j = np.arange(N_ARM_JOINTS)
    return 0.1 * j - 0.6 + 0.4 * np.sin(0.8 * t + 0.5 * j)


def commanded_positions(t: np.ndarray) -> np.ndarray:
    """Commanded joint angles: the measured trajectory 50 ms ahead (the robot lags)."""
    return joint_positions(np.asarray(t, dtype=np.float64) + 0.05)


def joint_efforts(t: np.ndarray) -> np.ndarray:
    """Joint torques [Nm]: joint j reports ``t + 10 j``, so each sample names its own time."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    return t + 10.0 * np.arange(N_ARM_JOINTS)


def gripper_commands(t: np.ndarray) -> np.ndarray:
    """(left, right) gripper commands in 0..1, ramping with time."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    return np.clip(np.concatenate([0.2 * t, 0.1 * t + 0.05], axis=-1), 0.0, 1.0)


def wrenches(t: np.ndarray) -> np.ndarray:
    """(left Fx..Tz, right Fx..Tz): component k reports ``t + 100 k``."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    return t + 100.0 * np.arange(EE_WRENCH_DIM)


def frame_level(frame_index: int | np.ndarray) -> int | np.ndarray:
    """Red level of the left half of frame ``frame_index`` (the right half shows 255 - level)."""
    return 20 + (np.asarray(frame_index) * 9) % 200


def camera_green(camera_number: int) -> int:
    return 40 + 70 * camera_number


@dataclass
class SyntheticBagTruth:
    """What was written: header stamps and bag record times (ns) of each topic's messages."""

    path: Path
    start_ns: int
    stamps: dict[str, np.ndarray] = field(default_factory=dict)
    record_times: dict[str, np.ndarray] = field(default_factory=dict)
    camera_topics: dict[str, str] = field(default_factory=dict)

    def seconds(self, topic: str) -> np.ndarray:
        return (self.stamps[topic] - self.start_ns) / 1e9


def _jittered_stamps(
    rng: np.random.Generator, start_ns: int, duration_s: float, rate_hz: float, jitter_s: float
) -> np.ndarray:
    n = int(duration_s * rate_hz) + 1
    ideal = np.arange(n) / rate_hz
    jitter = rng.uniform(-jitter_s, jitter_s, n) if jitter_s else np.zeros(n)
    stamps = start_ns + np.round((ideal + jitter) * 1e9).astype(np.int64)
    return np.sort(stamps)


def _drop(stamps: np.ndarray, start_ns: int, windows: Iterable[tuple[float, float]]) -> np.ndarray:
    keep = np.ones(len(stamps), bool)
    for t0, t1 in windows:
        rel = (stamps - start_ns) / 1e9
        keep &= ~((rel >= t0) & (rel < t1))
    return stamps[keep]


def marker_frame(shape: tuple[int, int], camera_number: int, frame_index: int) -> np.ndarray:
    """Frame whose colours encode the camera and the frame number (see ``frame_level``)."""
    height, width = shape
    level = frame_level(frame_index)
    frame = np.empty((height, width, 3), np.uint8)
    frame[:, : width // 2, 0] = level
    frame[:, width // 2 :, 0] = 255 - level
    frame[..., 1] = camera_green(camera_number)
    frame[..., 2] = 128
    return frame


def write_synthetic_bag(
    path: str | Path,
    *,
    storage: str = "sqlite3",
    duration_s: float = 3.0,
    start_time_s: float = 1_700_000_000.0,
    image_shape: tuple[int, int] = (64, 80),
    image_formats: str | Sequence[str] = "rgb8",
    camera_topics: Mapping[str, str] | None = None,
    joint_rate_hz: float = 200.0,
    camera_rate_hz: float = 30.0,
    gripper_rate_hz: float = 50.0,
    wrench_rate_hz: float = 100.0,
    commanded_rate_hz: float | None = 100.0,
    commanded_type: str = "joint_state",
    per_arm_joint_states: bool = False,
    lbr_namespaces: bool = False,
    gripper_type: str = "float64",
    with_wrench: bool = True,
    external_torque: bool = False,
    drop: Mapping[str, Sequence[tuple[float, float]]] | None = None,
    frame_source: Callable[[int, int], np.ndarray] | None = None,
    embed_definitions: bool = True,
    seed: int = 0,
) -> SyntheticBagTruth:
    """Write one recording to ``path`` and return the stamps of everything written.

    Topics: ``/lbr/joint_states`` (or ``/left/joint_states`` and ``/right/joint_states``),
    three cameras, ``/left_gripper/command`` and ``/right_gripper/command`` (std_msgs/Float64
    without header, or sensor_msgs/JointState), ``/left/wrench`` and ``/right/wrench``
    (WrenchStamped), optionally ``/lbr/command/joint_states`` (commanded JointState, or
    ``/lbr/command/joint_position`` with std_msgs/Float64MultiArray) and
    ``/lbr/external_torque`` (JointState effort). ``drop`` removes messages of a topic in
    time windows (seconds from the start) to create gaps. ``frame_source(camera_number,
    frame_index)`` returns RGB frames of ``image_shape`` instead of the marker frames.

    ``lbr_namespaces``: two lbr_fri_ros2_stack arms under the namespaces left and right, each
    with ``/<ns>/lbr/joint_states`` (names lbr_A1..lbr_A7 on both) and ``/<ns>/lbr/state``
    (lbr_fri_idl/LBRState: measured and commanded positions, measured and external torque;
    no header) in place of the commanded and external-torque topics; the grippers publish
    JointState on ``/<ns>/gripper/joint_states`` with the same joint name on both.
    ``embed_definitions=False`` writes an sqlite3 bag without message definitions, as ROS 2
    Humble records them.
    """
    if storage not in _STORAGES:
        raise ValueError(f"storage: expected one of {sorted(_STORAGES)}, found {storage!r}")
    camera_topics = dict(camera_topics or DEFAULT_CAMERA_TOPICS)
    if isinstance(image_formats, str):
        image_formats = [image_formats] * len(camera_topics)
    bad = [f for f in image_formats if f not in IMAGE_FORMATS]
    if bad or len(image_formats) != len(camera_topics):
        raise ValueError(
            f"image_formats: expected {len(camera_topics)} of {IMAGE_FORMATS}, "
            f"found {list(image_formats)}"
        )
    if not embed_definitions and storage != "sqlite3":
        raise ValueError(f"embed_definitions=False: only for sqlite3 bags, found {storage!r}")
    rng = np.random.default_rng(seed)
    store = typestore()
    types = store.types
    start_ns = int(round(start_time_s * 1e9))
    truth = SyntheticBagTruth(path=Path(path), start_ns=start_ns, camera_topics=camera_topics)
    drop = drop or {}
    # (record time, topic, stamp, payload maker) for every message; written in record order.
    messages: list[tuple[int, str, int, object]] = []

    def schedule(topic: str, rate_hz: float, jitter_s: float, make) -> None:
        stamps = _drop(
            _jittered_stamps(rng, start_ns, duration_s, rate_hz, jitter_s),
            start_ns,
            drop.get(topic, ()),
        )
        truth.stamps[topic] = stamps
        delays = rng.integers(200_000, 3_000_000, len(stamps))  # 0.2-3 ms transport delay
        truth.record_times[topic] = stamps + delays
        for index, (stamp, delay) in enumerate(zip(stamps, delays, strict=True)):
            messages.append((int(stamp + delay), topic, int(stamp), (make, index)))

    def header(stamp: int, frame_id: str = ""):
        time = types["builtin_interfaces/msg/Time"](
            sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000
        )
        return types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)

    def joint_state(stamp: int, names, positions, efforts=()):
        return types["sensor_msgs/msg/JointState"](
            header=header(stamp),
            name=list(names),
            position=np.asarray(positions, np.float64),
            velocity=np.zeros(0, np.float64),
            effort=np.asarray(efforts, np.float64),
        )

    def seconds(stamp: int) -> float:
        return (stamp - start_ns) / 1e9

    names = LEFT_JOINT_NAMES + RIGHT_JOINT_NAMES
    if lbr_namespaces or per_arm_joint_states:
        # One JointState topic per arm: under the lbr stack's namespaces both arms use the
        # same joint names (and publish their own state), otherwise each arm its own names.
        for side in ARMS:
            columns = arm_joint_slice(side)
            prefix = f"/{side}/lbr" if lbr_namespaces else f"/{side}"
            arm_names = LBR_JOINT_NAMES if lbr_namespaces else names[columns]
            schedule(
                f"{prefix}/joint_states",
                joint_rate_hz,
                0.0015,
                lambda s, i, c=columns, n=arm_names: joint_state(
                    s, n, joint_positions(seconds(s))[c], joint_efforts(seconds(s))[c]
                ),
            )
            if lbr_namespaces:
                schedule(
                    f"{prefix}/state",
                    joint_rate_hz,
                    0.0015,
                    lambda s, i, c=columns: _lbr_state(types, s, seconds(s), c),
                )
    else:
        schedule(
            "/lbr/joint_states",
            joint_rate_hz,
            0.0015,
            lambda s, i: joint_state(
                s, names, joint_positions(seconds(s)), joint_efforts(seconds(s))
            ),
        )
    # Namespaced arms carry their commanded positions and external torques in LBRState.
    commanded_rate_hz = None if lbr_namespaces else commanded_rate_hz
    if commanded_rate_hz and commanded_type == "joint_state":
        schedule(
            "/lbr/command/joint_states",
            commanded_rate_hz,
            0.002,
            lambda s, i: joint_state(s, names, commanded_positions(seconds(s))),
        )
    elif commanded_rate_hz and commanded_type == "float64_multi_array":
        schedule(
            "/lbr/command/joint_position",
            commanded_rate_hz,
            0.002,
            lambda s, i: types["std_msgs/msg/Float64MultiArray"](
                layout=types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                data=commanded_positions(seconds(s)),
            ),
        )
    elif commanded_rate_hz:
        raise ValueError(
            f"commanded_type: expected joint_state or float64_multi_array, found {commanded_type!r}"
        )
    if external_torque and not lbr_namespaces:
        schedule(
            "/lbr/external_torque",
            joint_rate_hz,
            0.0015,
            lambda s, i: joint_state(s, names, [], -joint_efforts(seconds(s))),
        )
    for side_index, side in enumerate(ARMS):
        if gripper_type == "float64":
            make = lambda s, i, k=side_index: types["std_msgs/msg/Float64"](  # noqa: E731
                data=float(gripper_commands(seconds(s))[k])
            )
        elif gripper_type == "joint_state":
            name = LBR_GRIPPER_JOINT if lbr_namespaces else f"{side}_gripper"
            make = lambda s, i, k=side_index, n=name: joint_state(  # noqa: E731
                s, [n], [gripper_commands(seconds(s))[k]]
            )
        else:
            raise ValueError(
                f"gripper_type: expected float64 or joint_state, found {gripper_type!r}"
            )
        gripper_topic = (
            f"/{side}/gripper/joint_states" if lbr_namespaces else f"/{side}_gripper/command"
        )
        schedule(gripper_topic, gripper_rate_hz, 0.003, make)
        if with_wrench:
            schedule(
                f"/{side}/wrench",
                wrench_rate_hz,
                0.002,
                lambda s, i, a=side: _wrench_msg(types, header(s), wrenches(seconds(s)), a),
            )
    for number, (topic, fmt) in enumerate(zip(camera_topics.values(), image_formats, strict=True)):

        def make_image(s, i, n=number, f=fmt):
            frame = (frame_source or partial(marker_frame, image_shape))(n, i)
            return _image_msg(types, header(s, f"camera_{n}"), frame, f)

        schedule(topic, camera_rate_hz, 0.004, make_image)

    messages.sort(key=lambda m: (m[0], m[1]))
    with Writer(Path(path), version=9, storage_plugin=_STORAGES[storage]) as writer:
        connections = {}
        for _, topic, _, (make, _) in messages:
            if topic not in connections:
                msgtype = make(start_ns, 0).__msgtype__
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        for record_time, topic, stamp, (make, index) in messages:
            connection = connections[topic]
            msg = make(stamp, index)
            writer.write(connection, record_time, store.serialize_cdr(msg, msg.__msgtype__))
    if not embed_definitions:
        _drop_definitions(Path(path))
    return truth


def _drop_definitions(bag: Path) -> None:
    """Leave the message types of an sqlite3 bag undefined, as Humble's recorder does."""
    with sqlite3.connect(bag / f"{bag.name}.db3") as db:
        db.execute("DELETE FROM message_definitions")


def _lbr_state(types, stamp: int, t: float, columns: slice):
    """One arm's LBRState at ``t`` seconds; its time stamp is the controller's clock."""
    controller_ns = stamp + int(CONTROLLER_CLOCK_OFFSET_S * 1e9)

    def seven(values: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(values[columns], np.float64)

    return types[LBR_STATE](
        sample_time=0.005,
        session_state=4,  # COMMANDING_ACTIVE
        connection_quality=3,  # EXCELLENT
        safety_state=0,
        operation_mode=1,
        drive_state=1,
        client_command_mode=1,  # POSITION
        overlay_type=1,
        control_mode=0,
        time_stamp_sec=controller_ns // 1_000_000_000,
        time_stamp_nano_sec=controller_ns % 1_000_000_000,
        measured_joint_position=seven(joint_positions(t)),
        commanded_joint_position=seven(commanded_positions(t)),
        measured_torque=seven(joint_efforts(t)),
        commanded_torque=np.zeros(JOINTS_PER_ARM),
        external_torque=seven(-joint_efforts(t)),
        ipo_joint_position=seven(commanded_positions(t)),
        tracking_performance=1.0,
    )


def _wrench_msg(types, header, values: np.ndarray, arm: str):
    wrench = values[wrench_slice(arm)]
    force, torque = wrench[:3], wrench[3:]
    vector = types["geometry_msgs/msg/Vector3"]
    return types["geometry_msgs/msg/WrenchStamped"](
        header=header,
        wrench=types["geometry_msgs/msg/Wrench"](
            force=vector(x=force[0], y=force[1], z=force[2]),
            torque=vector(x=torque[0], y=torque[1], z=torque[2]),
        ),
    )


def _image_msg(types, header, rgb: np.ndarray, fmt: str):
    height, width = rgb.shape[:2]
    if fmt in ("rgb8", "bgr8"):
        pixels = rgb if fmt == "rgb8" else rgb[..., ::-1]
        return types["sensor_msgs/msg/Image"](
            header=header,
            height=height,
            width=width,
            encoding=fmt,
            is_bigendian=0,
            step=width * 3,
            data=np.ascontiguousarray(pixels).reshape(-1),
        )
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == "jpeg" else []
    ok, encoded = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", rgb[..., ::-1], params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {fmt} frame")
    return types["sensor_msgs/msg/CompressedImage"](
        header=header, format=f"rgb8; {fmt} compressed bgr8", data=encoded.reshape(-1)
    )
