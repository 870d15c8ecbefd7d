"""Scripted expert for the pouring task: phase-based, IK-driven, slow like teleoperation.

Order (thesis Table 5.2): the RIGHT arm reaches, grasps and lifts the empty target and holds
it; the LEFT arm reaches, grasps and lifts the filled source, approaches the target, tilts
about the source's lip until the grains flow, waits until the source is empty, turns
upright and backs off; the right arm sets the filled target down on the table and lets go
(carried home it would tilt with the hand and lose grains), and both arms return home.
Every seed draws its own speeds, pour angle, pour duration and waypoints, so the
demonstrations are multimodal. Joint speeds stay below ``SPEED_FRACTION`` of the iiwa's
data-sheet limits, as a teleoperator's would.

The expert reads the simulator's ground truth (container poses, grain counts) the way a
teleoperator reads the scene, and outputs the env's 16-d action (joint targets from IK).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

import mujoco
import numpy as np

from diffpour.common.schema import COMMAND_OFFSET
from diffpour.sim.perturbation import CommandOffsets, CommandPerturbation
from diffpour.sim.pouring_env import ARMS, JOINT_SPEED_LIMITS, PouringEnv, grasp_rotation

# Fraction of the data-sheet joint speed the expert never exceeds.
SPEED_FRACTION = 0.5
# [m] the source's near wall kept above the target's rim while it tilts, and the extra
# height it keeps while nearly upright (fading out by 45 degrees).
RIM_MARGIN = 0.025
UPRIGHT_EXTRA_MARGIN = 0.02
# [m] where a seed's lip goes over the target (ExpertParams.lip_offset, lip_height_pour),
# named so that what-if studies (benchmarks/bench_expert_pour_tolerance.py) read them.
LIP_OFFSET_RANGE = (0.008, 0.018)
LIP_HEIGHT_POUR_RANGE = (0.012, 0.025)


class Phase(IntEnum):
    RIGHT_REACH = 0
    RIGHT_GRASP = 1
    RIGHT_LIFT = 2
    LEFT_REACH = 3
    LEFT_GRASP = 4
    LEFT_LIFT = 5
    APPROACH = 6
    POUR = 7
    WAIT = 8
    UPRIGHT = 9
    PLACE = 10
    RETURN_HOME = 11
    DONE = 12


@dataclass(frozen=True)
class ExpertParams:
    """Per-seed style of the demonstrator."""

    speed: float  # Cartesian speed [m/s]
    turn_speed: float  # rotational speed [rad/s]
    left_pitch: float  # [rad] gripper tilted down while grasping the source: a flat hand
    # stays clear of the right hand when the source is tilted
    right_pitch: float  # [rad] the same for the right hand and the target
    right_yaw: float  # [rad] heading of the right arm's grasp: from the side, out of the way
    pregrasp_distance: float  # [m] stand-off: along the approach axis (right), above (left)
    hover_height: float  # [m] above the stand-off point, where the reach starts descending
    grasp_height: float  # fraction of the container height
    close_time: float  # [s]
    hold_xyz: tuple[float, float, float]  # where the right arm holds the target (centre)
    lift_height: float  # [m] source lift above the target's rim
    lip_offset: float  # [m] lip placed this far from the target axis towards the source
    lip_height_start: float  # [m] lip above the target rim when upright
    lip_height_pour: float  # [m] lip above the target rim when tilted
    pour_angle: float  # [rad]
    pour_time: float  # [s] to reach the pour angle
    settle_wait: float  # [s] to wait once the source is empty
    max_stream: int  # grains in the air above which the tilt pauses
    left_approach_pitch: float  # [rad] the left hand's tilt while it comes down from above
    max_outflow: int  # grains leaving the source in one control step above which the tilt
    # eases back: a pile that slides out at once overflows the target

    @classmethod
    def sample(cls, rng: np.random.Generator) -> ExpertParams:
        return cls(
            speed=float(rng.uniform(0.07, 0.12)),
            turn_speed=float(rng.uniform(0.5, 0.8)),
            left_pitch=math.radians(rng.uniform(10.0, 20.0)),
            right_pitch=math.radians(rng.uniform(30.0, 42.0)),
            right_yaw=math.radians(rng.uniform(65.0, 85.0)),
            pregrasp_distance=float(rng.uniform(0.07, 0.11)),
            hover_height=float(rng.uniform(0.08, 0.14)),
            grasp_height=float(rng.uniform(0.45, 0.6)),
            close_time=float(rng.uniform(0.6, 1.0)),
            hold_xyz=(
                float(rng.uniform(0.62, 0.68)),
                float(rng.uniform(-0.10, -0.05)),
                float(rng.uniform(0.10, 0.15)),
            ),
            lift_height=float(rng.uniform(0.05, 0.09)),
            lip_offset=float(rng.uniform(*LIP_OFFSET_RANGE)),
            lip_height_start=float(rng.uniform(0.135, 0.15)),
            lip_height_pour=float(rng.uniform(*LIP_HEIGHT_POUR_RANGE)),
            pour_angle=math.radians(rng.uniform(115.0, 135.0)),
            pour_time=float(rng.uniform(5.0, 8.0)),
            settle_wait=float(rng.uniform(0.5, 1.5)),
            max_stream=int(rng.integers(3, 7)),
            # Drawn last, so that every other style parameter of a seed is unchanged.
            left_approach_pitch=math.radians(rng.uniform(45.0, 60.0)),
            max_outflow=int(rng.integers(2, 5)),
        )


def min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def slerp(r0: np.ndarray, r1: np.ndarray, s: float) -> np.ndarray:
    q0, q1 = np.empty(4), np.empty(4)
    mujoco.mju_mat2Quat(q0, r0.reshape(-1))
    mujoco.mju_mat2Quat(q1, r1.reshape(-1))
    if np.dot(q0, q1) < 0:
        q1 = -q1
    dq = np.empty(4)
    neg = np.empty(4)
    mujoco.mju_negQuat(neg, q0)
    mujoco.mju_mulQuat(dq, neg, q1)
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, dq, 1.0)
    step = np.empty(4)
    mujoco.mju_axisAngle2Quat(step, vel / (np.linalg.norm(vel) + 1e-12), np.linalg.norm(vel) * s)
    out = np.empty(4)
    mujoco.mju_mulQuat(out, q0, step)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, out)
    return mat.reshape(3, 3)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def rotation_angle(r0: np.ndarray, r1: np.ndarray) -> float:
    return float(math.acos(np.clip((np.trace(r0.T @ r1) - 1.0) / 2.0, -1.0, 1.0)))


class ScriptedExpert:
    """Drives a PouringEnv; call ``act()`` once per control step until ``done``."""

    def __init__(self, env: PouringEnv, seed: int | None = None):
        self.env = env
        self.rng = np.random.default_rng(None if seed is None else seed + 7919)
        self.params = ExpertParams.sample(self.rng)
        self.dt = env.control_dt
        self.max_joint_step = SPEED_FRACTION * JOINT_SPEED_LIMITS * self.dt
        self.q_cmd = {arm: env.home_q[7 * k : 7 * k + 7].copy() for k, arm in enumerate(ARMS)}
        self.grip = {"left": 0.0, "right": 0.0}
        self.phase = Phase.RIGHT_REACH
        self.grasp_goal: dict[str, np.ndarray] = {}  # each reach's grasp TCP position
        self.done = False
        self._script = self._run()

    # -- low-level motion ----------------------------------------------------------------
    def _action(self) -> np.ndarray:
        return np.concatenate(
            [self.q_cmd["left"], self.q_cmd["right"], [self.grip["left"], self.grip["right"]]]
        )

    def _tcp_cmd(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        return self.env.ik[arm].forward(self.q_cmd[arm])

    def distance_to_grasp(self, arm: str) -> float:
        """How far [m] the arm's commanded TCP is from its reach's grasp position (inf
        before its reach begins)."""
        goal = self.grasp_goal.get(arm)
        return math.inf if goal is None else float(np.linalg.norm(self._tcp_cmd(arm)[0] - goal))

    def _solve(self, arm: str, pos: np.ndarray, rot: np.ndarray, q_from: np.ndarray):
        k = ARMS.index(arm)
        rest = self.env.home_q[7 * k : 7 * k + 7]
        q, _ = self.env.ik[arm].solve(pos, rot, q_from, rest, max_iters=30)
        return q

    def _speed_excess(self, arm: str, q: np.ndarray) -> float:
        """Largest joint step from the current command to ``q``, in units of the limit."""
        return float(np.max(np.abs(q - self.q_cmd[arm]) / self.max_joint_step))

    def _step_towards(self, arm: str, q: np.ndarray) -> None:
        """Commands ``q``; a step over the speed limit is scaled down as a whole (clipping
        joints one by one would break the elbow's null-space motion)."""
        self.q_cmd[arm] = self.q_cmd[arm] + (q - self.q_cmd[arm]) / max(
            1.0, self._speed_excess(arm, q))

    def _goto_pose(self, arm: str, pos: np.ndarray, rot: np.ndarray) -> None:
        self._step_towards(arm, self._solve(arm, pos, rot, self.q_cmd[arm]))

    def _follow(self, arm: str, path: np.ndarray) -> Iterator:
        """Commands a joint path (one sample per planned control step), slowed down where a
        step would exceed the speed limit: the geometry of the path is kept, its timing
        stretched (where the redundant elbow swings, say)."""
        u, last = 0.0, len(path) - 1

        def at(x: float) -> np.ndarray:
            i = min(int(x), last - 1)
            return path[i] + (x - i) * (path[i + 1] - path[i])

        while u < last:
            u_next = min(u + 1.0, float(last))
            # The path is a straight line within a sample interval: a few rescalings find
            # the furthest point within the speed limit, also across a sample.
            for _ in range(4):
                excess = self._speed_excess(arm, at(u_next))
                if excess <= 1.0:
                    break
                u_next = u + (u_next - u) / excess
            self._step_towards(arm, at(u_next))
            u = u_next
            yield

    def _duration(self, dist: float, angle: float, minimum: float = 1.0) -> float:
        p = self.params
        return max(minimum, dist / p.speed, angle / p.turn_speed)

    def plan_line(self, arm: str, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint path (one sample per control step) of a min-jerk Cartesian line from the
        commanded pose to ``pos``, ``rot`` at the expert's speed, through the IK."""
        pos0, rot0 = self._tcp_cmd(arm)
        duration = self._duration(np.linalg.norm(pos - pos0), rotation_angle(rot0, rot))
        n = max(1, round(duration / self.dt))
        path = [self.q_cmd[arm].copy()]
        for i in range(1, n + 1):
            s = min_jerk(i / n)
            path.append(self._solve(arm, pos0 + s * (pos - pos0), slerp(rot0, rot, s), path[-1]))
        return np.array(path)

    def _move(self, arm: str, pos: np.ndarray, rot: np.ndarray, phase: Phase) -> Iterator:
        """A min-jerk Cartesian line to the pose, through the IK, at the expert's speed."""
        self.phase = phase
        yield from self._follow(arm, self.plan_line(arm, pos, rot))

    def _move_joints(self, arm: str, q_goal: np.ndarray, phase: Phase, duration: float) -> Iterator:
        self.phase = phase
        q0 = self.q_cmd[arm].copy()
        n = max(1, round(duration / self.dt))
        yield from self._follow(arm, np.array([q0 + min_jerk(i / n) * (q_goal - q0)
                                               for i in range(n + 1)]))

    def _gripper(self, arm: str, goal: float, phase: Phase, hold: float) -> Iterator:
        self.phase = phase
        g0 = self.grip[arm]
        n = max(1, round(self.params.close_time / self.dt))
        for i in range(1, n + 1):
            self.grip[arm] = g0 + (goal - g0) * (i / n)
            yield
        yield from self._wait(phase, hold)

    def _wait(self, phase: Phase, seconds: float) -> Iterator:
        self.phase = phase
        for _ in range(max(1, round(seconds / self.dt))):
            yield

    # -- task geometry -------------------------------------------------------------------
    def _container_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.env.container_pose(name)

    def _grasp_pose(self, arm: str, name: str) -> tuple[np.ndarray, float]:
        """(grasp TCP position, heading) for a side grasp of a standing container.

        The left hand heads away from its base; the right hand grasps the target from its
        outer side, so that the two hands stay apart while the source is tilted over the
        target.
        """
        geom = getattr(self.env.config.scene, name)
        centre, _ = self._container_pose(name)
        base = self.env.data.xpos[self.env.model.body(f"{arm}/link_0").id]
        yaw = math.atan2(centre[1] - base[1], centre[0] - base[0])
        if arm == "right":
            yaw = self.params.right_yaw
        return centre + np.array([0.0, 0.0, self.params.grasp_height * geom.height]), yaw

    def reach_poses(self, arm: str, name: str
                    ) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
        """(grasp TCP position, rotation, the (position, rotation) waypoints before it).

        Every reach hovers above its stand-off first: a straight line from home could sweep
        the fingers through the container. The right hand then comes in along its approach
        axis. The left hand comes straight down onto the source instead, pitched steeply and
        levelled to its grasp pitch on the last stretch: its container stands so close to
        the base that a stand-off behind the grasp puts the wrist nearer the shoulder than
        the elbow can fold (``benchmarks/bench_expert_reach.py``). The jaw gap (105 mm open)
        straddles the source (60 mm) on the way down.
        """
        p = self.params
        pitch = p.left_pitch if arm == "left" else p.right_pitch
        pos, yaw = self._grasp_pose(arm, name)
        rot = grasp_rotation(yaw, pitch)
        if arm == "left":
            approach_rot = grasp_rotation(yaw, p.left_approach_pitch)
            pre = pos + np.array([0.0, 0.0, p.pregrasp_distance])
        else:
            approach_rot = rot
            pre = pos - p.pregrasp_distance * rot[:, 2] + np.array([0.0, 0.0, 0.03])
        hover = pre + np.array([0.0, 0.0, p.hover_height])
        return pos, rot, [(hover, approach_rot), (pre, approach_rot)]

    def _reach_and_grasp(self, arm: str, name: str, reach: Phase, grasp: Phase) -> Iterator:
        pos, rot, waypoints = self.reach_poses(arm, name)
        self.grasp_goal[arm] = pos
        for waypoint, waypoint_rot in waypoints:
            yield from self._move(arm, waypoint, waypoint_rot, reach)
        yield from self._move(arm, pos, rot, reach)
        yield from self._gripper(arm, 1.0, grasp, hold=0.5)

    def _relative(self, arm: str, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The container pose in the commanded TCP frame (the grasp as it actually is)."""
        c_pos, c_rot = self._container_pose(name)
        t_pos, t_rot = self.env.tcp_pose(arm)
        return t_rot.T @ (c_pos - t_pos), t_rot.T @ c_rot

    def _tcp_for_container(self, rel, c_pos, c_rot) -> tuple[np.ndarray, np.ndarray]:
        rel_pos, rel_rot = rel
        t_rot = c_rot @ rel_rot.T
        return c_pos - t_rot @ rel_pos, t_rot

    # -- the script ----------------------------------------------------------------------
    def _run(self) -> Iterator:
        p = self.params
        src_geom = self.env.config.scene.source
        tgt_geom = self.env.config.scene.target

        # Right arm: grasp the empty target and hold it up in the middle.
        yield from self._reach_and_grasp("right", "target", Phase.RIGHT_REACH, Phase.RIGHT_GRASP)
        rel_t = self._relative("right", "target")
        t_pos, t_rot = self._container_pose("target")
        up = t_pos + np.array([0.0, 0.0, 0.05])
        yield from self._move("right", *self._tcp_for_container(rel_t, up, t_rot), Phase.RIGHT_LIFT)
        hold = np.array(p.hold_xyz)
        yield from self._move("right", *self._tcp_for_container(rel_t, hold, t_rot),
                              Phase.RIGHT_LIFT)
        yield from self._wait(Phase.RIGHT_LIFT, 0.5)

        # Left arm: grasp the filled source and lift it above the target's rim.
        yield from self._reach_and_grasp("left", "source", Phase.LEFT_REACH, Phase.LEFT_GRASP)
        rel_s = self._relative("left", "source")
        s_pos, s_rot = self._container_pose("source")
        tgt_pos, tgt_rot = self._container_pose("target")
        rim_z = tgt_pos[2] + tgt_rot[2, 2] * tgt_geom.height
        lift = np.array([s_pos[0], s_pos[1], rim_z + p.lift_height + 0.02])
        yield from self._move("left", *self._tcp_for_container(rel_s, lift, s_rot),
                              Phase.LEFT_LIFT)

        # Geometry of the pour: tilt about a horizontal axis, pivoting on the source's lip.
        rel_s = self._relative("left", "source")
        s_pos, s_rot = self._container_pose("source")
        towards = tgt_pos[:2] - s_pos[:2]
        towards = np.array([*towards / np.linalg.norm(towards), 0.0])
        tilt_axis = np.cross([0.0, 0.0, 1.0], towards)
        lip_offset = s_rot[:, 2] * src_geom.height + towards * src_geom.outer_radius
        target_axis = tgt_pos[:2] - towards[:2] * p.lip_offset

        # Lowest lip height that keeps the source's near wall above the target's rim, with
        # a margin that is wider while the source is nearly upright (the carry, the start of
        # the tilt): a policy that follows these demonstrations a little low still clears
        # the rim. From 45 degrees on, where the grains flow, the pour itself is unchanged.
        reach = tgt_geom.outer_radius + p.lip_offset + src_geom.wall + 0.005

        def lip_height(angle: float) -> float:
            if angle >= math.pi / 2:
                return p.lip_height_pour
            drop = min(src_geom.height * math.cos(angle), reach / max(math.tan(angle), 1e-6))
            margin = RIM_MARGIN + UPRIGHT_EXTRA_MARGIN * max(0.0, 1.0 - angle / (math.pi / 4))
            return max(p.lip_height_pour, min(p.lip_height_start, drop + margin))

        def pour_pose(angle: float, lift: float = 0.0):
            lip = np.array([target_axis[0], target_axis[1], rim_z + lip_height(angle) + lift])
            rot = axis_rotation(tilt_axis, angle)
            self.planned_source = (lip - rot @ lip_offset, rot @ s_rot)
            return self._tcp_for_container(rel_s, *self.planned_source)

        # Carry at the lift's height until above the pour's start, then come straight down.
        start = pour_pose(0.0)
        above = max(0.0, lift[2] - self.planned_source[0][2])
        yield from self._move("left", *pour_pose(0.0, above), Phase.APPROACH)
        yield from self._move("left", *start, Phase.APPROACH)
        # Re-read the grasp (the cup may have slid a little in the fingers during the carry)
        # and settle smoothly onto the corrected pose.
        rel_s = self._relative("left", "source")
        yield from self._move("left", *pour_pose(0.0), Phase.APPROACH)
        yield from self._wait(Phase.APPROACH, 0.3)

        # Tilt briskly until just before the grains start to flow, then slowly, pausing
        # while a stream is in the air (as a person pouring watches the flow).
        self.phase = Phase.POUR
        onset = math.radians(55.0)
        n_fast = max(1, round(0.3 * p.pour_time / self.dt))
        for i in range(1, n_fast + 1):
            self._goto_pose("left", *pour_pose(onset * min_jerk(i / n_fast)))
            yield
        rate = (p.pour_angle - onset) / (0.7 * p.pour_time)
        angle = onset
        in_source = self.env.info()["grains"]["source"]
        while angle < p.pour_angle:
            grains = self.env.info()["grains"]
            outflow, in_source = in_source - grains["source"], grains["source"]
            if outflow > p.max_outflow:
                angle = max(onset, angle - rate * self.dt)
            elif grains["flight"] <= p.max_stream:
                angle = min(p.pour_angle, angle + rate * self.dt)
            self._goto_pose("left", *pour_pose(angle))
            yield

        # Wait until the source is empty and nothing is in the air; tilt further if needed.
        angle = p.pour_angle
        for extra in (0.0, math.radians(10.0), math.radians(20.0)):
            if extra:
                angle = p.pour_angle + extra
                yield from self._move("left", *pour_pose(angle), Phase.WAIT)
            if (yield from self._wait_until_empty(timeout=6.0)):
                break
        yield from self._wait(Phase.WAIT, p.settle_wait)

        # Turn upright: re-read the grasp (the cup may have slid in the fingers while
        # pouring), rise off the target first, then rotate back about the lip.
        rel_s = self._relative("left", "source")
        yield from self._move("left", *pour_pose(angle), Phase.UPRIGHT)
        n = max(1, round(0.7 * p.pour_time / self.dt))
        self.phase = Phase.UPRIGHT
        for i in range(1, n + 1):
            s = i / n
            lift = 0.03 * min(1.0, 3.0 * s)
            self._goto_pose("left", *pour_pose(angle * (1.0 - min_jerk(s)), lift))
            yield
        # Back off the target before heading home.
        s_pos, s_rot = self._container_pose("source")
        back = s_pos + np.array([0.0, 0.0, 0.04]) - towards * 0.08
        yield from self._move("left", *self._tcp_for_container(rel_s, back, s_rot), Phase.UPRIGHT)

        # Right arm: set the filled target down below where it was held, let go, withdraw
        # along the approach axis.
        rel_t = self._relative("right", "target")
        t_pos, t_rot = self._container_pose("target")
        on_table = np.array([t_pos[0], t_pos[1], 0.003])
        yield from self._move("right", *self._tcp_for_container(rel_t, on_table, t_rot),
                              Phase.PLACE)
        yield from self._gripper("right", 0.0, Phase.PLACE, hold=0.3)
        tcp_pos, tcp_rot = self._tcp_cmd("right")
        withdraw = tcp_pos - self.params.pregrasp_distance * tcp_rot[:, 2] + [0.0, 0.0, 0.03]
        yield from self._move("right", withdraw, tcp_rot, Phase.PLACE)

        for arm in ARMS:
            k = ARMS.index(arm)
            home = self.env.home_q[7 * k : 7 * k + 7]
            home_pos, home_rot = self.env.ik[arm].forward(home)
            yield from self._move(arm, home_pos, home_rot, Phase.RETURN_HOME)
            yield from self._move_joints(arm, home, Phase.RETURN_HOME, 1.0)
        self.phase = Phase.DONE

    def _wait_until_empty(self, timeout: float):
        self.phase = Phase.WAIT
        quiet = 0
        for _ in range(round(timeout / self.dt)):
            g = self.env.info()["grains"]
            quiet = quiet + 1 if g["source"] == 0 and g["flight"] == 0 else 0
            if quiet * self.dt >= 0.5:
                return True
            yield
        return False

    def act(self) -> np.ndarray:
        """The next action; after the script ends it holds the last command."""
        if not self.done:
            try:
                next(self._script)
            except StopIteration:
                self.done = True
        self.env.set_phase(int(self.phase))
        return self._action()


def run_expert_episode(env: PouringEnv, seed: int, max_steps: int | None = None,
                       record: bool = True, linger_steps: int = 10,
                       perturbation: CommandPerturbation | None = None):
    """Runs one demonstration; returns (success, info, steps) with steps a list of dicts.

    Each step holds the observation the action was chosen from, the action, the offset the
    command sent carried (``perturbation``; zeros without one), the expert's phase, the
    grain counts and the object poses.
    """
    obs = env.reset(seed=seed)
    expert = ScriptedExpert(env, seed=seed)
    offsets = None if perturbation is None else CommandOffsets(perturbation, seed, env.control_dt)
    max_steps = max_steps or env.config.max_steps
    steps = []
    info = env.info()
    lingered = 0
    for _ in range(max_steps):
        action = expert.act()
        offset = (np.zeros_like(action) if offsets is None
                  else offsets.next(expert.phase, expert.distance_to_grasp))
        if record:
            g = info["grains"]
            steps.append({
                **obs,
                "action": action.astype(np.float32),
                COMMAND_OFFSET: offset.astype(np.float32),
                "phase": int(expert.phase),
                "grains_source": g["source"],
                "grains_target": g["target"],
                "grains_spilled": g["spilled"],
                "grains_flight": g["flight"],
                "object_state": info["object_state"],
            })
        obs, _, terminated, truncated, info = env.step(action + offset)
        if terminated or truncated:
            break
        if expert.done:
            lingered += 1
            if lingered >= linger_steps:
                break
    return bool(info["success"]), info, steps
