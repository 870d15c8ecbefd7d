"""Grain bookkeeping: where every active grain is (source, target, in flight, spilled).

A grain is *in* a container when it lies inside the container's inner cylinder (in the
container's own frame, so a tilted container still counts), up to a small margin above the
rim. A grain outside both containers is *in flight* while it is above the target's rim and
still moving, and *spilled* otherwise (it can no longer land in the target). The four
counts always add up to the number of active grains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffpour.sim.scene import ContainerGeometry

# Grains resting slower than this (m/s) outside both containers are spilled.
REST_SPEED = 0.05
RIM_MARGIN = 0.015


@dataclass(frozen=True)
class GrainCounts:
    source: int
    target: int
    flight: int
    spilled: int

    @property
    def total(self) -> int:
        return self.source + self.target + self.flight + self.spilled


def inside_container(
    points: np.ndarray, pos: np.ndarray, rot: np.ndarray, geom: ContainerGeometry
) -> np.ndarray:
    """Boolean mask of world ``points`` (N, 3) inside a container at (pos, rot)."""
    local = (points - pos) @ rot  # rows: rot.T @ (p - pos)
    radial = np.hypot(local[:, 0], local[:, 1])
    return (
        (radial < geom.inner_radius + 0.002)
        & (local[:, 2] > -0.005)
        & (local[:, 2] < geom.height + RIM_MARGIN)
    )


def count_grains(
    points: np.ndarray,
    speeds: np.ndarray,
    source_pose: tuple[np.ndarray, np.ndarray],
    target_pose: tuple[np.ndarray, np.ndarray],
    source_geom: ContainerGeometry,
    target_geom: ContainerGeometry,
) -> tuple[GrainCounts, np.ndarray]:
    """Counts and a per-grain label array (0 source, 1 target, 2 flight, 3 spilled)."""
    in_source = inside_container(points, *source_pose, source_geom)
    in_target = inside_container(points, *target_pose, target_geom) & ~in_source
    outside = ~(in_source | in_target)
    target_rim_z = (target_pose[0] + target_pose[1][:, 2] * target_geom.height)[2]
    flying = outside & (points[:, 2] > target_rim_z) & (speeds > REST_SPEED)
    labels = np.full(len(points), 3, dtype=np.int8)
    labels[in_source] = 0
    labels[in_target] = 1
    labels[flying] = 2
    counts = GrainCounts(
        source=int(in_source.sum()),
        target=int(in_target.sum()),
        flight=int(flying.sum()),
        spilled=int((labels == 3).sum()),
    )
    return counts, labels
