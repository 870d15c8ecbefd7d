"""The validated settings of a bag conversion (from conf/convert_bags.yaml).

Every mistake in the config is a :class:`BagConfigError` whose one-line message names the key,
what it expects and what it found.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from diffpour.common.schema import ARMS, JOINTS_PER_ARM

ACTION_SOURCES = ("auto", "commanded", "next_measured")

# Keys the config may hold, per section (a typo is refused instead of silently ignored).
_KEYS = {
    "": (
        "input",
        "output",
        "rate_hz",
        "image_size",
        "max_gap_s",
        "joint_states",
        "cameras",
        "grippers",
        "wrench",
        "external_torque",
        "commanded",
        "action_source",
        "defaults",  # Hydra's, present when the YAML file is loaded as is
        "hydra",
    ),
    "joint_states": ("topics", "left_joint_names", "right_joint_names"),
    "grippers": ("left", "right", "open_value", "closed_value", "hold"),
    "grippers.left": ("topic", "joint_name"),
    "grippers.right": ("topic", "joint_name"),
    "wrench": ARMS,
    "external_torque": ("topics",),
    "commanded": ("topics",),
}


class BagConfigError(ValueError):
    """The conversion config is wrong, or does not match what a bag holds (topic, type, names)."""


@dataclass(frozen=True)
class GripperSpec:
    topic: str
    joint_name: str | None = None


@dataclass(frozen=True)
class JointTopics:
    """The topics that carry one per-joint signal of both arms.

    Shared (``per_arm=False``): every topic may hold joints of either arm, each joint found by
    its name, so the two arms' names must differ. Per arm (``per_arm=True``, ``topics`` =
    (left, right)): the topic decides the arm and the names only the order within it, so both
    arms may use the same names, as two lbr_fri_ros2_stack arms launched under namespaces do.
    """

    topics: tuple[str, ...] = ()
    per_arm: bool = False

    def for_arm(self, arm: str) -> tuple[str, ...]:
        """The topics to search for ``arm``'s joints."""
        return (self.topics[ARMS.index(arm)],) if self.per_arm else self.topics

    def keyed(self, key: str) -> list[tuple[str, str]]:
        """(config key, topic) per topic: ``key.left`` and ``key.right`` per arm, else ``key``."""
        if self.per_arm:
            return [(f"{key}.{arm}", topic) for arm, topic in zip(ARMS, self.topics, strict=True)]
        return [(key, topic) for topic in self.topics]

    def summary(self) -> list[str] | dict[str, str]:
        return dict(zip(ARMS, self.topics, strict=True)) if self.per_arm else list(self.topics)

    def __bool__(self) -> bool:
        return bool(self.topics)


@dataclass(frozen=True)
class ConversionSpec:
    """Which topic feeds which dataset field, and how the streams are aligned."""

    joint_states: JointTopics
    left_joint_names: tuple[str, ...]
    right_joint_names: tuple[str, ...]
    cameras: Mapping[str, str]
    left_gripper: GripperSpec
    right_gripper: GripperSpec
    gripper_open_value: float = 0.0
    gripper_closed_value: float = 1.0
    gripper_hold: bool = False
    wrench_topics: tuple[str, ...] = ()  # (left, right) or empty
    external_torque: JointTopics = JointTopics()
    commanded: JointTopics = JointTopics()
    action_source: str = "auto"
    rate_hz: float = 10.0
    image_size: tuple[int, int] = (240, 320)
    max_gap_s: float = 0.1

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.left_joint_names + self.right_joint_names

    def arm_joint_names(self, arm: str) -> tuple[str, ...]:
        return self.left_joint_names if arm == "left" else self.right_joint_names

    def __post_init__(self) -> None:
        problems = []
        if not self.joint_states:
            problems.append("joint_states.topics: expected at least one topic, found none")
        for side, names in (("left", self.left_joint_names), ("right", self.right_joint_names)):
            if len(names) != JOINTS_PER_ARM or len(set(names)) != JOINTS_PER_ARM:
                problems.append(
                    f"joint_states.{side}_joint_names: expected {JOINTS_PER_ARM} distinct names, "
                    f"found {list(names)}"
                )
        shared = set(self.left_joint_names) & set(self.right_joint_names)
        if shared and not self.joint_states.per_arm:
            problems.append(
                f"joint_states: both arms list the joint names {sorted(shared)}, but "
                f"joint_states.topics {list(self.joint_states.topics)} are shared by the arms, "
                "where a name must pick one joint; give one topic per arm, "
                "joint_states.topics={left: TOPIC, right: TOPIC} (the topic decides the arm), "
                "or distinct names"
            )
        for key, source in (
            ("joint_states.topics", self.joint_states),
            ("external_torque.topics", self.external_torque),
            ("commanded.topics", self.commanded),
        ):
            if source.per_arm and source.topics[0] == source.topics[1]:
                problems.append(
                    f"{key}: expected a different topic per arm, found {source.topics[0]} for "
                    "both (a topic both arms publish on is given as a list, with distinct names)"
                )
        if not self.cameras:
            problems.append("cameras: expected at least one camera topic, found none")
        if len(self.wrench_topics) not in (0, 2):
            problems.append(
                f"wrench: expected both left and right topics or neither, found "
                f"{list(self.wrench_topics)}"
            )
        if self.gripper_open_value == self.gripper_closed_value:
            problems.append(
                f"grippers: open_value and closed_value must differ, both are "
                f"{self.gripper_open_value}"
            )
        if self.action_source not in ACTION_SOURCES:
            problems.append(
                f"action_source: expected one of {list(ACTION_SOURCES)}, "
                f"found {self.action_source!r}"
            )
        if self.action_source == "commanded" and not self.commanded:
            problems.append("action_source=commanded needs commanded.topics, found none")
        if self.rate_hz <= 0:
            problems.append(f"rate_hz: expected a positive rate, found {self.rate_hz}")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            problems.append(
                f"image_size: expected [height, width] > 0, found {list(self.image_size)}"
            )
        if self.max_gap_s <= 0:
            problems.append(f"max_gap_s: expected a positive gap, found {self.max_gap_s}")
        if problems:
            raise BagConfigError("convert_bags config: " + "; ".join(problems))

    @classmethod
    def from_config(cls, cfg: Mapping) -> "ConversionSpec":
        """Build from the ``convert_bags`` config (a dict or an OmegaConf node)."""
        _check_keys(cfg, "")
        joints = _section(cfg, "joint_states", required=True)
        grippers = _section(cfg, "grippers", required=True)
        wrench = _section(cfg, "wrench")
        cameras = _section(cfg, "cameras", required=True)
        return cls(
            joint_states=_joint_topics(joints.get("topics"), "joint_states.topics"),
            left_joint_names=_names(joints, "left_joint_names"),
            right_joint_names=_names(joints, "right_joint_names"),
            cameras={
                str(key): _topic(topic, f"cameras.{key}") for key, topic in cameras.items() if topic
            },
            left_gripper=_gripper(grippers, "left"),
            right_gripper=_gripper(grippers, "right"),
            gripper_open_value=_number(grippers.get("open_value", 0.0), "grippers.open_value"),
            gripper_closed_value=_number(
                grippers.get("closed_value", 1.0), "grippers.closed_value"
            ),
            gripper_hold=_flag(grippers.get("hold", False), "grippers.hold"),
            wrench_topics=tuple(
                _topic(wrench[side], f"wrench.{side}") for side in ARMS if wrench.get(side)
            ),
            external_torque=_joint_topics(
                _section(cfg, "external_torque").get("topics"), "external_torque.topics"
            ),
            commanded=_joint_topics(_section(cfg, "commanded").get("topics"), "commanded.topics"),
            action_source=str(cfg.get("action_source", "auto")),
            rate_hz=_number(cfg.get("rate_hz", 10.0), "rate_hz"),
            image_size=_image_size(cfg.get("image_size", (240, 320))),
            max_gap_s=_number(cfg.get("max_gap_s", 0.1), "max_gap_s"),
        )

    def summary(self) -> dict:
        """JSON-ready description, stored with the dataset."""
        return {
            "joint_state_topics": self.joint_states.summary(),
            "left_joint_names": list(self.left_joint_names),
            "right_joint_names": list(self.right_joint_names),
            "cameras": dict(self.cameras),
            "grippers": [self.left_gripper.topic, self.right_gripper.topic],
            "wrench_topics": list(self.wrench_topics),
            "external_torque_topics": self.external_torque.summary(),
            "commanded_topics": self.commanded.summary(),
            "action_source": self.action_source,
            "rate_hz": self.rate_hz,
            "image_size": list(self.image_size),
            "max_gap_s": self.max_gap_s,
        }


def _fail(key: str, expected: str, found) -> BagConfigError:
    shown = found if isinstance(found, str | int | float | bool | None) else _plain(found)
    return BagConfigError(f"convert_bags config: {key}: expected {expected}, found {shown!r}")


def _plain(value):
    """Lists and dicts of an OmegaConf node, for messages."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_plain(v) for v in value]
    return value


def _check_keys(section: Mapping, name: str) -> None:
    unknown = sorted(str(key) for key in section if key not in _KEYS[name])
    if unknown:
        where = f"{name}: " if name else ""
        raise BagConfigError(
            f"convert_bags config: {where}unknown key {unknown[0]!r}; expected one of "
            f"{list(_KEYS[name])}"
        )


def _section(cfg: Mapping, name: str, required: bool = False) -> Mapping:
    value = cfg.get(name)
    if value is None and not required:
        return {}
    if not isinstance(value, Mapping):
        raise _fail(name, "a mapping of settings", value)
    if name in _KEYS:
        _check_keys(value, name)
    return value


def _topic(value, key: str) -> str:
    if not isinstance(value, str) or not value.startswith("/"):
        raise _fail(key, "a topic name starting with '/'", value)
    return value


def _joint_topics(value, key: str) -> JointTopics:
    """A topic, a list of topics (shared by the arms) or {left: TOPIC, right: TOPIC}."""
    if not value:
        return JointTopics()
    if isinstance(value, str):
        return JointTopics((_topic(value, key),))
    if isinstance(value, Mapping):
        if set(value) != set(ARMS):
            raise _fail(key, "{left: TOPIC, right: TOPIC} with both arms", value)
        return JointTopics(tuple(_topic(value[arm], f"{key}.{arm}") for arm in ARMS), True)
    if isinstance(value, Sequence):
        return JointTopics(tuple(_topic(t, key) for t in value))
    raise _fail(key, "a topic, a list of topics or {left: TOPIC, right: TOPIC}", value)


def _names(joints: Mapping, name: str) -> tuple[str, ...]:
    key, value = f"joint_states.{name}", joints.get(name)
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise _fail(key, f"a list of {JOINTS_PER_ARM} joint names", value)
    return tuple(str(name) for name in value)


def _number(value, key: str) -> float:
    if isinstance(value, bool):
        raise _fail(key, "a number", value)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise _fail(key, "a number", value) from None


def _flag(value, key: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(key, "true or false", value)
    return value


def _image_size(value) -> tuple[int, int]:
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != 2:
        raise _fail("image_size", "[height, width]", value)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise _fail("image_size", "[height, width] in whole pixels", value)
    return (int(value[0]), int(value[1]))


def _gripper(grippers: Mapping, side: str) -> GripperSpec:
    key = f"grippers.{side}"
    value = grippers.get(side)
    if isinstance(value, str):
        return GripperSpec(topic=_topic(value, key))
    if not isinstance(value, Mapping) or not value.get("topic"):
        raise _fail(key, "a topic, or {topic: TOPIC, joint_name: NAME}", value)
    _check_keys(value, key)
    joint_name = value.get("joint_name")
    if joint_name is not None and not isinstance(joint_name, str):
        raise _fail(f"{key}.joint_name", "a joint name or null", joint_name)
    return GripperSpec(topic=_topic(value["topic"], f"{key}.topic"), joint_name=joint_name)
