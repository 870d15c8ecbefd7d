"""The tool on each arm's flange, as the gravity model sees it.

An arm carries one of: the simulator's gripper (``"sim_gripper"``, the default: the Hand-E-like
gripper of ``iiwa7.xml``, 1.00 kg with its fingers), no tool (``None``: a bare flange, or a
tool whose weight the recorded torque already excludes), or a :class:`Tool` measured in the
lab. In config (``task.tool``) each arm is given by name::

    tool:
      left: sim_gripper
      right: {mass: 0.93, com: [0, 0, 0.06], inertia: [0.0012, 0.0012, 0.0008], tcp: [0, 0, 0.16]}
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from diffpour.common.schema import ARMS

SIM_GRIPPER = "sim_gripper"
_TOOL_KEYS = ("mass", "com", "inertia", "tcp")


@dataclass(frozen=True)
class Tool:
    """A rigid tool on the flange, in flange axes (z points out of the flange).

    ``mass`` [kg]; ``com`` [m]: its centre of mass; ``inertia`` [kg m^2] about the centre of
    mass, ``(ixx, iyy, izz)`` or ``(ixx, iyy, izz, ixy, ixz, iyz)`` (None: a point mass; the
    gravity torque does not depend on it, the inverse dynamics does); ``tcp`` [m]: where a
    held object sits, the payload estimate's default point.
    """

    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: tuple[float, ...] | None = None
    tcp: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not np.isfinite(self.mass) or self.mass < 0:
            raise ValueError(f"tool mass: expected a finite value >= 0 [kg], found {self.mass}")
        for name in ("com", "tcp"):
            value = getattr(self, name)
            if len(value) != 3 or not np.all(np.isfinite(value)):
                raise ValueError(f"tool {name}: expected (x, y, z) [m], found {value}")
        if self.inertia is not None:
            _check_inertia(self.inertia)

    def inertia_matrix(self) -> np.ndarray | None:
        """The 3x3 inertia about the centre of mass, None for a point mass."""
        return None if self.inertia is None else _matrix(self.inertia)


ToolSetting = Tool | str | None  # a Tool, SIM_GRIPPER, or None for a bare flange


def _check_inertia(inertia: Sequence[float]) -> None:
    if len(inertia) not in (3, 6) or not np.all(np.isfinite(inertia)):
        raise ValueError(
            "tool inertia: expected (ixx, iyy, izz) or (ixx, iyy, izz, ixy, ixz, iyz) "
            f"[kg m^2], found {tuple(inertia)}"
        )
    principal = np.linalg.eigvalsh(_matrix(inertia))  # ascending
    a, b, c = principal
    if a < 0 or a + b < c * (1 - 1e-9):
        raise ValueError(
            f"tool inertia: not a rigid body's (principal moments {principal.round(8).tolist()} "
            f"must be >= 0 and each at most the sum of the other two), found {tuple(inertia)}"
        )


def _matrix(inertia: Sequence[float]) -> np.ndarray:
    values = np.asarray(inertia, dtype=np.float64)
    if len(values) == 3:
        return np.diag(values)
    ixx, iyy, izz, ixy, ixz, iyz = values
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def parse_tool(value, key: str) -> ToolSetting:
    """One arm's setting from config: ``sim_gripper``, null, or {mass, com, inertia, tcp}."""
    if value is None or value == SIM_GRIPPER:
        return value
    if not isinstance(value, Mapping):
        raise ValueError(
            f"{key}: expected {SIM_GRIPPER!r}, null (bare flange) or "
            f"{{mass, com, inertia, tcp}}, found {value!r}"
        )
    unknown = sorted(str(k) for k in value if k not in _TOOL_KEYS)
    if unknown or "mass" not in value:
        raise ValueError(
            f"{key}: expected the keys {list(_TOOL_KEYS)} (mass required), found "
            f"{sorted(str(k) for k in value)}"
        )
    try:
        return Tool(
            mass=float(value["mass"]),
            com=_vector(value.get("com")),
            inertia=None if value.get("inertia") is None else _vector(value["inertia"]),
            tcp=_vector(value.get("tcp")),
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"{key}: {err}") from None


def _vector(value) -> tuple[float, ...]:
    return (0.0, 0.0, 0.0) if value is None else tuple(float(v) for v in value)


def parse_tools(value, key: str = "tool") -> dict[str, ToolSetting]:
    """Both arms' settings from config: {left: ..., right: ...}."""
    if not isinstance(value, Mapping) or set(value) != set(ARMS):
        raise ValueError(
            f"{key}: expected {{left: TOOL, right: TOOL}} (each {SIM_GRIPPER!r}, null or "
            f"{{mass, com, inertia, tcp}}), found {value!r}"
        )
    return {arm: parse_tool(value[arm], f"{key}.{arm}") for arm in ARMS}
