"""The validated settings of a bag conversion (from conf/convert_bags.yaml)."""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

ACTION_SOURCES = ("auto", "commanded", "next_measured")
ARM_JOINTS = 7


@dataclass(frozen=True)
class GripperSpec:
    topic: str
    joint_name: str | None = None


@dataclass(frozen=True)
class ConversionSpec:
    """Which topic feeds which dataset field, and how the streams are aligned."""

    joint_state_topics: tuple[str, ...]
    left_joint_names: tuple[str, ...]
    right_joint_names: tuple[str, ...]
    cameras: Mapping[str, str]
    left_gripper: GripperSpec
    right_gripper: GripperSpec
    gripper_open_value: float = 0.0
    gripper_closed_value: float = 1.0
    gripper_hold: bool = False
    wrench_topics: tuple[str, ...] = ()  # (left, right) or empty
    external_torque_topics: tuple[str, ...] = ()
    commanded_topics: tuple[str, ...] = ()
    action_source: str = "auto"
    rate_hz: float = 10.0
    image_size: tuple[int, int] = (240, 320)
    max_gap_s: float = 0.1

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.left_joint_names + self.right_joint_names

    def __post_init__(self) -> None:
        problems = []
        if not self.joint_state_topics:
            problems.append("joint_states.topics: expected at least one topic, found none")
        for side, names in (("left", self.left_joint_names), ("right", self.right_joint_names)):
            if len(names) != ARM_JOINTS or len(set(names)) != ARM_JOINTS:
                problems.append(
                    f"joint_states.{side}_joint_names: expected {ARM_JOINTS} distinct names, "
                    f"found {list(names)}"
                )
        if shared := set(self.left_joint_names) & set(self.right_joint_names):
            problems.append(f"joint_states: names listed for both arms: {sorted(shared)}")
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
        if self.action_source == "commanded" and not self.commanded_topics:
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
            raise ValueError("convert_bags config: " + "; ".join(problems))

    @classmethod
    def from_config(cls, cfg: Mapping) -> "ConversionSpec":
        """Build from the ``convert_bags`` config (a dict or an OmegaConf node)."""
        joints = cfg["joint_states"]
        grippers = cfg["grippers"]
        wrench = cfg.get("wrench") or {}
        wrench_topics = tuple(t for t in (wrench.get("left"), wrench.get("right")) if t)
        return cls(
            joint_state_topics=_topics(joints["topics"]),
            left_joint_names=tuple(joints["left_joint_names"]),
            right_joint_names=tuple(joints["right_joint_names"]),
            cameras={str(k): str(v) for k, v in cfg["cameras"].items() if v},
            left_gripper=_gripper(grippers["left"]),
            right_gripper=_gripper(grippers["right"]),
            gripper_open_value=float(grippers.get("open_value", 0.0)),
            gripper_closed_value=float(grippers.get("closed_value", 1.0)),
            gripper_hold=bool(grippers.get("hold", False)),
            wrench_topics=wrench_topics,
            external_torque_topics=_topics((cfg.get("external_torque") or {}).get("topics")),
            commanded_topics=_topics((cfg.get("commanded") or {}).get("topics")),
            action_source=str(cfg.get("action_source", "auto")),
            rate_hz=float(cfg.get("rate_hz", 10.0)),
            image_size=tuple(int(v) for v in cfg.get("image_size", (240, 320))),
            max_gap_s=float(cfg.get("max_gap_s", 0.1)),
        )

    def summary(self) -> dict:
        """JSON-ready description, stored with the dataset."""
        return {
            "joint_state_topics": list(self.joint_state_topics),
            "left_joint_names": list(self.left_joint_names),
            "right_joint_names": list(self.right_joint_names),
            "cameras": dict(self.cameras),
            "grippers": [self.left_gripper.topic, self.right_gripper.topic],
            "wrench_topics": list(self.wrench_topics),
            "external_torque_topics": list(self.external_torque_topics),
            "commanded_topics": list(self.commanded_topics),
            "action_source": self.action_source,
            "rate_hz": self.rate_hz,
            "image_size": list(self.image_size),
            "max_gap_s": self.max_gap_s,
        }


def _topics(value: str | Sequence[str] | None) -> tuple[str, ...]:
    if not value:
        return ()
    if isinstance(value, str):
        return (value,)
    return tuple(str(v) for v in value if v)


def _gripper(value: Mapping | str) -> GripperSpec:
    if isinstance(value, str):
        return GripperSpec(topic=value)
    if not value or not value.get("topic"):
        raise ValueError(f"convert_bags config: grippers: expected a topic per arm, found {value}")
    return GripperSpec(topic=str(value["topic"]), joint_name=value.get("joint_name"))
