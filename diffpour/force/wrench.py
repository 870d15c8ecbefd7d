"""Mass estimation from the estimated end-effector wrench and the pouring ratio rho.

Thesis section 5.2 / Table 5.1: between two successive steps i-1, i the force changes by
dF_k = F_{i,k} - F_{i-1,k} (k = x, y, z); the lever arm is ignored and the mass change is
dm = |dF| / g. Section 4.3.2 / equation 4.1: the normalized pouring progress ratio
rho = W_total / (W_container + W_liquid,initial), with rho_min = W_container / (W_container +
W_liquid,initial); rho ~ 1 right after a successful grasp, ~0 when the grasp failed and
settles near rho_min when the container is empty.

Weights are expressed as masses [kg] throughout (W / g), so rho is the same either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffpour.common.schema import EE_WRENCH_DIM, wrench_force_slice

# Table 5.1 of the thesis divides by 9.81 (9.80665 changes its second decimal in grams).
GRAVITY = 9.81


def force_increments(forces: np.ndarray) -> np.ndarray:
    """dF_i = F_i - F_{i-1} for successive force samples (N, 3) -> (N - 1, 3)."""
    forces = np.asarray(forces, dtype=np.float64)
    if forces.ndim != 2 or forces.shape[1] != 3:
        raise ValueError(f"forces must be (N, 3) [Fx Fy Fz], found shape {forces.shape}")
    return np.diff(forces, axis=0)


def incremental_mass(delta_force: np.ndarray, g: float = GRAVITY):
    """|dF| [N] and dm = |dF| / g [kg] for force increments (N, 3)."""
    delta_force = np.asarray(delta_force, dtype=np.float64)
    if delta_force.ndim != 2 or delta_force.shape[1] != 3:
        raise ValueError(f"delta_force must be (N, 3), found shape {delta_force.shape}")
    magnitude = np.linalg.norm(delta_force, axis=1)
    return magnitude, magnitude / g


@dataclass
class MassEstimationTable:
    """Table 5.1: per step dF, |dF|, dm, ground truth and relative error."""

    steps: np.ndarray  # int (N,)
    delta_force: np.ndarray  # (N, 3) [N]
    force_magnitude: np.ndarray  # (N,) [N]
    delta_mass_g: np.ndarray  # (N,) [g]
    ground_truth_g: np.ndarray  # (N,) [g]
    error_pct: np.ndarray  # (N,) |dm - truth| / truth [%]

    @property
    def mean_delta_mass_g(self) -> float:
        return float(np.mean(self.delta_mass_g))

    @property
    def mean_error_pct(self) -> float:
        return float(np.mean(self.error_pct))

    @property
    def max_error_pct(self) -> float:
        return float(np.max(self.error_pct))

    @property
    def max_error_step(self) -> int:
        return int(self.steps[int(np.argmax(self.error_pct))])

    def rows(self) -> list[dict]:
        return [
            {
                "step": int(s), "dFx": float(d[0]), "dFy": float(d[1]), "dFz": float(d[2]),
                "abs_dF": float(f), "dm_g": float(m), "ground_truth_g": float(gt),
                "error_pct": float(e),
            }
            for s, d, f, m, gt, e in zip(self.steps, self.delta_force, self.force_magnitude,
                                         self.delta_mass_g, self.ground_truth_g, self.error_pct,
                                         strict=True)
        ]

    def to_markdown(self) -> str:
        lines = ["| Step | dFx [N] | dFy [N] | dFz [N] | abs dF [N] | dm [g] | Ground truth [g] "
                 "| Error [%] |", "|" + "---|" * 8]
        for r in self.rows():
            lines.append(
                f"| {r['step']} | {r['dFx']:.3f} | {r['dFy']:.3f} | {r['dFz']:.3f} | "
                f"{r['abs_dF']:.3f} | {r['dm_g']:.1f} | {r['ground_truth_g']:.1f} | "
                f"{r['error_pct']:.1f} |"
            )
        lines.append(f"\nmean dm {self.mean_delta_mass_g:.1f} g, mean relative error "
                     f"{self.mean_error_pct:.1f} %, max {self.max_error_pct:.1f} % "
                     f"(step {self.max_error_step})")
        return "\n".join(lines)


def mass_estimation_table(
    delta_force: np.ndarray, ground_truth_g, steps=None, g: float = GRAVITY,
    mass_decimals: int | None = None,
) -> MassEstimationTable:
    """Table 5.1 from force increments (N, 3) and the true mass change per step [g].

    ``mass_decimals`` rounds dm [g] before the error is taken, as the printed table did
    (its error column follows from dm rounded to 0.1 g, i.e. ``mass_decimals=1``).
    """
    magnitude, delta_mass = incremental_mass(delta_force, g)
    n = len(magnitude)
    truth = np.broadcast_to(np.asarray(ground_truth_g, dtype=np.float64), (n,)).copy()
    if np.any(truth == 0):
        raise ValueError("ground_truth_g must be non-zero for a relative error, found "
                         f"{truth.tolist()}")
    steps = np.arange(1, n + 1) if steps is None else np.asarray(steps, dtype=np.int64)
    if len(steps) != n:
        raise ValueError(f"steps has {len(steps)} entries, expected {n} (one per increment)")
    delta_mass_g = delta_mass * 1000.0
    if mass_decimals is not None:
        delta_mass_g = np.round(delta_mass_g, int(mass_decimals))
    error = np.abs(delta_mass_g - np.abs(truth)) / np.abs(truth) * 100.0
    return MassEstimationTable(steps, np.asarray(delta_force, dtype=np.float64), magnitude,
                               delta_mass_g, truth, error)


def arm_forces(ee_wrench: np.ndarray, arm: str = "left") -> np.ndarray:
    """The arm's [Fx Fy Fz] (T, 3) from an ee_wrench array (T, 12)."""
    ee_wrench = np.asarray(ee_wrench, dtype=np.float64)
    if ee_wrench.ndim != 2 or ee_wrench.shape[1] != EE_WRENCH_DIM:
        raise ValueError(f"ee_wrench must be (T, {EE_WRENCH_DIM}) = left/right [F T], found "
                         f"{ee_wrench.shape}")
    return ee_wrench[:, wrench_force_slice(arm)]


def mass_table_from_wrench(
    ee_wrench: np.ndarray, sample_indices, true_mass_kg: np.ndarray, arm: str = "left",
    g: float = GRAVITY,
) -> MassEstimationTable:
    """Table 5.1 for a recorded episode: the wrench is sampled at ``sample_indices``; the truth
    of each increment is the change of ``true_mass_kg`` (T,) between the same samples."""
    sample_indices = np.asarray(sample_indices, dtype=np.int64)
    if len(sample_indices) < 2:
        raise ValueError(f"need at least 2 sample indices, found {sample_indices.tolist()}")
    forces = arm_forces(ee_wrench, arm)[sample_indices]
    truth_g = np.abs(np.diff(np.asarray(true_mass_kg, dtype=np.float64)[sample_indices])) * 1e3
    return mass_estimation_table(force_increments(forces), truth_g,
                                 steps=np.arange(2, len(sample_indices) + 1), g=g)


def mass_increment_indices(mass_kg: np.ndarray, increment_kg: float, start: int = 0,
                           stop: int | None = None) -> np.ndarray:
    """Steps at which ``mass_kg`` has changed by another ``increment_kg`` since ``start``:
    the sampling of Table 5.1 (equal mass steps) applied to a continuous recording."""
    mass_kg = np.asarray(mass_kg, dtype=np.float64)
    stop = len(mass_kg) if stop is None else stop
    if increment_kg <= 0:
        raise ValueError(f"increment_kg must be > 0, found {increment_kg}")
    change = np.abs(mass_kg[start:stop] - mass_kg[start])
    level = np.floor(change / increment_kg + 1e-9)
    firsts = [0] + [int(i) for i in np.flatnonzero(np.diff(level) > 0) + 1]
    return start + np.asarray(firsts, dtype=np.int64)


def mass_from_wrench(ee_wrench: np.ndarray, arm: str = "left", tare_index: int | None = None,
                     g: float = GRAVITY) -> np.ndarray:
    """W_total as a mass [kg]: |F| / g of the arm's force, after subtracting the force at
    ``tare_index`` (e.g. a step before the grasp) to remove a constant sensor offset."""
    forces = arm_forces(ee_wrench, arm)
    if tare_index is not None:
        forces = forces - forces[int(tare_index)]
    return np.linalg.norm(forces, axis=1) / g


def rho_min(container_mass: float, initial_liquid_mass: float) -> float:
    """rho_min = W_container / (W_container + W_liquid,initial)."""
    total = float(container_mass) + float(initial_liquid_mass)
    if total <= 0:
        raise ValueError(f"container + initial liquid mass must be > 0, found {total}")
    return float(container_mass) / total


def pouring_ratio(total_mass: np.ndarray, container_mass: float,
                  initial_liquid_mass: float) -> np.ndarray:
    """Equation 4.1: rho = W_total / (W_container + W_liquid,initial)."""
    total = float(container_mass) + float(initial_liquid_mass)
    if total <= 0:
        raise ValueError(f"container + initial liquid mass must be > 0, found {total}")
    return np.asarray(total_mass, dtype=np.float64) / total


def initial_liquid_mass(total_mass: np.ndarray, grasp_index: int, container_mass: float,
                        window: int = 5) -> float:
    """W_liquid,initial measured right after the grasp: median of ``window`` steps from
    ``grasp_index`` minus the known container mass."""
    total_mass = np.asarray(total_mass, dtype=np.float64)
    segment = total_mass[int(grasp_index): int(grasp_index) + max(int(window), 1)]
    if len(segment) == 0:
        raise ValueError(f"grasp_index {grasp_index} is past the episode end ({len(total_mass)})")
    return float(np.median(segment)) - float(container_mass)


@dataclass
class PouringSignals:
    """rho over time and the thesis's two signals derived from it."""

    rho: np.ndarray  # (T,)
    rho_min: float
    grasp_confirmed: np.ndarray  # bool (T,): the container is held (rho well above 0)
    pour_complete: np.ndarray  # bool (T,): rho has settled near rho_min

    @property
    def completion_index(self) -> int:
        """First step flagged complete, -1 if none."""
        hits = np.flatnonzero(self.pour_complete)
        return int(hits[0]) if len(hits) else -1


def pouring_signals(rho: np.ndarray, rho_minimum: float, grasp_fraction: float = 0.5,
                    complete_tolerance: float = 0.05, stable_steps: int = 5,
                    stable_tolerance: float = 0.02) -> PouringSignals:
    """Grasp confirmation and completion from rho.

    grasp confirmed: rho >= ``grasp_fraction`` * rho_min, i.e. at least that share of the empty
    container's weight hangs on the arm (a failed grasp gives rho ~ 0). pour complete: the grasp
    holds, rho - rho_min <= ``complete_tolerance`` and rho varied by at most
    ``stable_tolerance`` over the last ``stable_steps`` steps.
    """
    rho = np.asarray(rho, dtype=np.float64).reshape(-1)
    grasp = rho >= grasp_fraction * rho_minimum
    near_min = (rho - rho_minimum) <= complete_tolerance
    window = max(int(stable_steps), 1)
    stable = np.zeros_like(grasp)
    for t in range(window - 1, len(rho)):
        recent = rho[t - window + 1: t + 1]
        stable[t] = recent.max() - recent.min() <= stable_tolerance
    return PouringSignals(rho, float(rho_minimum), grasp, grasp & near_min & stable)
