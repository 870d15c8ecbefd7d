"""Perturbed demonstrations (DART): the expert's commands are disturbed as they are sent,
and the store keeps the expert's own command as the action.

A policy trained only on the expert's states never sees a hand that has drifted from the
demonstrated path, so in closed loop its errors compound. Here each arm, while it reaches
(or carries, pours, places: the phases named in ``phases``), executes ``action + offset``
with ``offset`` a slowly varying random walk per joint (an Ornstein-Uhlenbeck process:
standard deviation ``std`` [rad], correlation time ``time_constant`` [s]); the expert keeps
planning from its own commands, so its recorded action leads the disturbed arm back to the
demonstrated path — the corrective label. Outside those phases the offset decays with the
same time constant.

The offsets sent are stored per step as ``command_offset`` (the servo's target was
``action + command_offset``), and drawn from the episode's seed, so a seed replays exactly.

A disturbed hand sometimes strikes the source on its way in and shoves it across the table;
such a demonstration may still pour, but a policy trained on it learns the shove (one did,
pushing the source a median 35 mm before closing). ``max_source_shift`` keeps only the
demonstrations whose source moved at most that far before the left grasp, and
``fade_distance`` scales each arm's offset down linearly to zero as its commanded hand comes
within that distance of its grasp position, so that the fingers arrive undisturbed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from diffpour.common import schema

# The offsets' stream is the episode seed's, apart from the expert's own draws.
_SEED_SALT = 104729


@dataclass(frozen=True)
class CommandPerturbation:
    std: float = 0.03  # [rad] stationary standard deviation of each joint's offset
    time_constant: float = 0.5  # [s]
    phases: tuple[str, ...] = ("LEFT_REACH",)
    max_source_shift: float | None = 0.005  # [m] before the left grasp; None: keep every one
    fade_distance: float = 0.08  # [m] the offset fades to zero as the hand comes this close
    # to its grasp position (0: no fade): on seeds 100-119 the source moved a median 0.3 mm
    # before the grasp, 15 of 20 within 5 mm (no fade: 7.3 mm, 4 of 20;
    # benchmarks/bench_perturbation_push.py)

    def __post_init__(self):
        from diffpour.sim.expert import Phase

        if not self.std >= 0.0:
            raise ValueError(f"command perturbation: std must be >= 0, found {self.std}")
        if not self.time_constant > 0.0:
            raise ValueError("command perturbation: time_constant must be > 0, found "
                             f"{self.time_constant}")
        if self.max_source_shift is not None and not self.max_source_shift >= 0.0:
            raise ValueError("command perturbation: max_source_shift must be >= 0 or null, "
                             f"found {self.max_source_shift}")
        if not self.fade_distance >= 0.0:
            raise ValueError("command perturbation: fade_distance must be >= 0, found "
                             f"{self.fade_distance}")
        object.__setattr__(self, "phases", tuple(self.phases))
        for name in self.phases:
            if name not in Phase.__members__ or perturbed_arm(name) is None:
                arm_phases = [p for p in Phase.__members__ if perturbed_arm(p)]
                raise ValueError(f"command perturbation: phase {name!r} is not one arm's "
                                 f"phase; choose from {arm_phases}")

    def to_dict(self) -> dict:
        return {**asdict(self), "phases": list(self.phases)}


def source_shift_before_grasp(object_state: np.ndarray, phase: np.ndarray) -> float:
    """How far [m] the source moved on the table between an episode's first step and its
    first step of the left grasp (its last step when it never got there)."""
    from diffpour.sim.expert import Phase

    xy = np.asarray(object_state)[:, :2]  # object_state: the source's pose first
    grasp = np.flatnonzero(np.asarray(phase) == Phase.LEFT_GRASP)
    until = int(grasp[0]) if len(grasp) else len(xy) - 1
    return float(np.linalg.norm(xy[until] - xy[0]))


def steps_source_shift(steps: list[dict]) -> float:
    """``source_shift_before_grasp`` of an episode recorded as ``run_expert_episode``'s steps."""
    return source_shift_before_grasp(np.stack([s[schema.OBJECT_STATE] for s in steps]),
                                     np.array([s[schema.PHASE] for s in steps]))


# The phases not named after an arm that one arm alone moves: the left carries and pours,
# the right sets the target down.
_ONE_ARM_PHASES = {"APPROACH": "left", "POUR": "left", "WAIT": "left", "UPRIGHT": "left",
                   "PLACE": "right"}


def perturbed_arm(phase_name: str) -> str | None:
    """The arm a phase moves (``LEFT_*``, ``RIGHT_*``, the pour's phases: the left, ``PLACE``:
    the right), None where both or neither move."""
    arm = phase_name.split("_", 1)[0].lower()
    return arm if arm in schema.ARMS else _ONE_ARM_PHASES.get(phase_name)


class CommandOffsets:
    """The offset process of one episode: ``next(phase)`` once per control step."""

    def __init__(self, perturbation: CommandPerturbation, seed: int, control_dt: float):
        from diffpour.sim.expert import Phase

        self.std = perturbation.std
        self.fade_distance = perturbation.fade_distance
        self.decay = math.exp(-control_dt / perturbation.time_constant)
        self.rng = np.random.default_rng(seed + _SEED_SALT)
        self.active = {int(Phase[name]): schema.arm_index(perturbed_arm(name))
                       for name in perturbation.phases}
        self.offset = np.zeros((len(schema.ARMS), schema.JOINTS_PER_ARM))

    def next(self, phase: int, distance_to_grasp=None) -> np.ndarray:
        """The (ACTION_DIM,) offset to add to this step's command (grippers: 0);
        ``distance_to_grasp(arm)`` [m] drives the fade (``fade_distance``)."""
        # Drawn at every step whatever the phase: a step's draw depends on the seed alone.
        shocks = self.rng.standard_normal(self.offset.shape)
        self.offset *= self.decay
        arm = self.active.get(int(phase))
        if arm is not None:
            self.offset[arm] += self.std * math.sqrt(1.0 - self.decay**2) * shocks[arm]
        scale = np.ones((len(schema.ARMS), 1))
        if self.fade_distance > 0.0 and distance_to_grasp is not None:
            scale[:, 0] = [min(1.0, distance_to_grasp(arm) / self.fade_distance)
                           for arm in schema.ARMS]
        out = np.zeros(schema.ACTION_DIM)
        out[: schema.N_ARM_JOINTS] = (scale * self.offset).reshape(-1)
        return out
