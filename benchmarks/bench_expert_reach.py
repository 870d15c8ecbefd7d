"""Where the scripted expert's left reach lies in the arm's workspace, seed by seed.

    python benchmarks/bench_expert_reach.py --n-seeds 100 --seed-offset 1000

Plans the left arm's three reach segments (home -> hover -> stand-off -> grasp) with the
expert's own Cartesian planner, without stepping the physics (the left arm and the source
have not moved before the left reach, up to the source being nudged by the right arm), and
reports per pose:

- the wrist centre's distance from the shoulder, against its least value at A4's limit
  (below it the pose is out of reach, whatever the IK does);
- the planned path's end error and the largest joint step between two path samples (a
  step over ``BRANCH_LEAP`` (the hand moves ~1 cm between samples) is the IK leaping to
  another branch of the redundant arm);
- how many path samples sit at A4's limit.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.expert import ScriptedExpert
from diffpour.sim.pouring_env import PouringEnv

ARM = "left"
BRANCH_LEAP = 0.5  # [rad] between two path samples 0.1 s apart


def wrist_geometry(env: PouringEnv) -> tuple[np.ndarray, float, float]:
    """(shoulder centre, wrist centre's distance behind the TCP along the approach axis,
    shoulder-to-wrist distance at A4's limit) of the left arm, from the model."""
    ik, model = env.ik[ARM], env.model
    joint = {i: model.joint(f"{ARM}/A{i}").id for i in (2, 4, 6, 7)}

    def centres(q):
        ik.forward(q)
        d = ik.data
        p6, a6 = d.xanchor[joint[6]], d.xaxis[joint[6]]
        p7, a7 = d.xanchor[joint[7]], d.xaxis[joint[7]]
        # The wrist centre: the point of A7's axis nearest to A6's axis.
        w, b = p7 - p6, a6 @ a7
        t = (b * (w @ a6) - (w @ a7)) / (1.0 - b * b)
        tcp = d.site_xpos[ik.site_id]
        approach = d.site_xmat[ik.site_id].reshape(3, 3)[:, 2]
        return d.xanchor[joint[2]].copy(), p7 + t * a7, tcp.copy(), approach.copy()

    q = env.home_q[:7].copy()
    shoulder, wrist, tcp, approach = centres(q)
    behind = float(-(wrist - tcp) @ approach)
    q[3] = ik.lower[3] - 0.02  # the joint's own limit, not the IK's margin
    shoulder_lim, wrist_lim, _, _ = centres(q)
    return shoulder, behind, float(np.linalg.norm(wrist_lim - shoulder_lim))


def reach_of_seed(env: PouringEnv, seed: int, shoulder, behind: float) -> dict:
    env.reset(seed=seed)
    expert = ScriptedExpert(env, seed=seed)
    pos, rot, waypoints = expert.reach_poses(ARM, "source")
    a4_limit = env.ik[ARM].lower[3]
    row = {"seed": seed}
    for name, (target, target_rot) in zip(("hover", "standoff", "grasp"),
                                          (*waypoints, (pos, rot)), strict=True):
        path = expert.plan_line(ARM, target, target_rot)
        expert.q_cmd[ARM] = path[-1]
        reached, _ = expert.env.ik[ARM].forward(path[-1])
        wrist = target - behind * target_rot[:, 2]
        row[name] = {
            "wrist_distance": float(np.linalg.norm(wrist - shoulder)),
            "end_error": float(np.linalg.norm(reached - target)),
            "largest_step": float(np.abs(np.diff(path, axis=0)).max(initial=0.0)),
            "samples_at_a4_limit": int(np.sum(path[:, 3] <= a4_limit + 1e-6)),
        }
    return row


def summary(rows: list[dict], reach_limit: float) -> dict:
    out = {}
    for name in ("hover", "standoff", "grasp"):
        dist = np.array([r[name]["wrist_distance"] for r in rows])
        err = np.array([r[name]["end_error"] for r in rows])
        out[name] = {
            "wrist_distance_min_median_max": [round(float(f(dist)), 3)
                                              for f in (np.min, np.median, np.max)],
            "out_of_reach": int(np.sum(dist < reach_limit)),
            "end_error_median_max_m": [round(float(np.median(err)), 3), round(float(err.max()), 3)],
            "paths_ending_over_1cm_off": int(np.sum(err > 0.01)),
        }
    out["seeds_with_branch_leaps"] = [r["seed"] for r in rows if max(
        r[n]["largest_step"] for n in ("hover", "standoff", "grasp")) > BRANCH_LEAP]
    out["seeds_at_a4_limit"] = sum(any(r[n]["samples_at_a4_limit"] for n in
                                       ("hover", "standoff", "grasp")) for r in rows)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-seeds", type=int, default=100)
    parser.add_argument("--seed-offset", type=int, default=1000)
    parser.add_argument("--json", help="write the per-seed rows and the summary here")
    args = parser.parse_args()
    env = PouringEnv(cameras=())
    shoulder, behind, reach_limit = wrist_geometry(env)
    rows = [reach_of_seed(env, s, shoulder, behind)
            for s in range(args.seed_offset, args.seed_offset + args.n_seeds)]
    result = {"wrist_behind_tcp_m": round(behind, 4),
              "shoulder_to_wrist_at_a4_limit_m": round(reach_limit, 4),
              "a4_limit_deg": round(math.degrees(0.02 - env.ik[ARM].lower[3]), 1),
              **summary(rows, reach_limit)}
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": result, "seeds": rows}, f, indent=1)
    env.close()


if __name__ == "__main__":
    main()
