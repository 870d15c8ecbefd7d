"""Does a policy look where the container is? Its chunks' response to a moved container,
against the demonstrations'.

A scripted expert's joint state already tells where its arm is heading, so a policy can
predict the next targets well by continuing the motion and never read the container's pose;
in closed loop it then drifts past the container. This measures that. For each validation
episode and each ``offset`` (control steps from the arm's first gripper close), the policy
predicts a chunk from the recorded observations, then again with the grasped container moved
by ``shift`` metres in +x and in +y in every observation step. The **gain** is how far the
hand's commanded position (forward kinematics of the chunk's last executed target) moves,
divided by ``shift``, averaged over x and y. The demonstrations' gain at the same step is the
least-squares slope of the recorded command's hand position on the container's initial
position over every episode of the store: 1.0 where the expert goes exactly where the
container is, smaller early in the reach. A policy far below it ignores the container.

    python -m diffpour.analysis.object_sensitivity CHECKPOINT [dataset=PATH] [arm=right]
        [offsets=-30,-15,-6] [shift=0.03] [num_inference_steps=10] [split=val] [json=PATH]

``split=train`` measures on the training episodes instead: a policy whose gain is high there
and low on the validation episodes has memorised the demonstrations' container positions.

Sampling uses DDIM (``num_inference_steps``) with one fixed seed for both predictions, so
the difference is the shift's alone. Only arms' containers in ``object_state`` (the
simulator's stores) can be moved.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from diffusers import DDIMScheduler

from diffpour.common.checkpoint import load_checkpoint
from diffpour.common.cli import parse_path_and_options, run_command
from diffpour.common.config import instantiate
from diffpour.common.schema import (
    ACTION,
    CONTAINERS,
    OBJECT_STATE,
    POSE_DIM,
    arm_joint_slice,
    gripper_column,
)
from diffpour.env_runner.grasp_diagnostics import CLOSED
from diffpour.force.gravity import default_model
from diffpour.policy.loading import config_from_checkpoint, load_policy
from diffpour.sim.pouring_env import GRASPED

GRASPED_CONTAINER = dict(GRASPED)  # each arm and the container it grasps
OPTIONS = ("dataset", "arm", "offsets", "shift", "num_inference_steps", "split", "json")
SPLITS = ("train", "val")


def container_xy_columns(arm: str) -> slice:
    """object_state's x, y columns of the container ``arm`` grasps."""
    start = CONTAINERS.index(GRASPED_CONTAINER[arm]) * POSE_DIM
    return slice(start, start + 2)


def close_steps(action: np.ndarray, episode_ends: np.ndarray, arm: str) -> np.ndarray:
    """Per episode, the buffer index of the arm's first gripper close command."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    column = gripper_column(arm)
    out = []
    for start, end in zip(starts, episode_ends, strict=True):
        closed = np.flatnonzero(action[start:end, column] > CLOSED)
        if len(closed) == 0:
            raise ValueError(f"an episode at steps {start}..{end} never closes the {arm} gripper")
        out.append(start + closed[0])
    return np.asarray(out)


def hand_xy(joint_targets: np.ndarray, arm: str) -> np.ndarray:
    """(N, 2) TCP x, y of (N, 7) joint targets of ``arm``."""
    model = default_model().arms[arm]
    return np.array([model.tcp_pose(q.astype(np.float64))[0][:2] for q in joint_targets])


def demonstration_gain(action: np.ndarray, object_state: np.ndarray,
                       episode_ends: np.ndarray, arm: str, offset: int) -> float:
    """Slope of the commanded hand x, y on the container's initial x, y at ``offset`` steps
    from each episode's close, averaged over x and y."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    steps = close_steps(action, episode_ends, arm) + offset
    hand = hand_xy(action[steps, arm_joint_slice(arm)], arm)
    container = object_state[starts, container_xy_columns(arm)]
    design = np.column_stack([container, np.ones(len(container))])
    coef, *_ = np.linalg.lstsq(design, hand, rcond=None)
    return float((coef[0, 0] + coef[1, 1]) / 2.0)


def _windows_at(dataset, steps: np.ndarray) -> list[int]:
    """Indices of the dataset's windows whose current observation step is in ``steps``."""
    current = dataset.sampler.window_steps(np.arange(len(dataset)), dataset.n_obs_steps)
    first_valid = current[:, 0] != current[:, 1] if dataset.n_obs_steps > 1 else True
    hits = np.flatnonzero(np.isin(current[:, -1], steps) & first_valid)
    return list(hits)


def policy_response(policy, obs: dict[str, torch.Tensor], arm: str, shift: float,
                    num_inference_steps: int) -> dict[str, np.ndarray]:
    """Last executed target's hand x, y for ``obs`` and for the container moved by
    ``shift`` in x and in y; {"base": (B, 2), "gain": (B,)}."""
    columns = container_xy_columns(arm)
    joints = arm_joint_slice(arm)

    def hand_of(batch):
        generator = torch.Generator().manual_seed(0)
        out = policy.predict_action(batch, generator=generator,
                                    num_inference_steps=num_inference_steps)
        return hand_xy(out["action"][:, -1, joints].numpy(), arm)

    base = hand_of(obs)
    gains = []
    for axis in (0, 1):
        moved = {k: v.clone() for k, v in obs.items()}
        moved[OBJECT_STATE][..., columns.start + axis] += shift
        gains.append((hand_of(moved)[:, axis] - base[:, axis]) / shift)
    return {"base": base, "gain": np.mean(gains, axis=0)}


def object_sensitivity(checkpoint: str | Path, dataset_path: str | None = None,
                       arm: str = "right", offsets: Sequence[int] = (-30, -15, -6),
                       shift: float = 0.03, num_inference_steps: int = 10,
                       split: str = "val") -> list[dict]:
    """One row per offset: the policy's and the demonstrations' gains and the policy's
    open-loop hand error on the ``split`` episodes (at most 10 of the training ones)."""
    if arm not in GRASPED_CONTAINER:
        raise ValueError(f"arm must be one of {sorted(GRASPED_CONTAINER)}, found {arm!r}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, found {split!r}")
    ckpt = load_checkpoint(checkpoint)
    cfg = config_from_checkpoint(ckpt)
    if dataset_path is not None:
        cfg.task.dataset_path = dataset_path
    if OBJECT_STATE not in cfg.shape_meta.obs:
        raise ValueError(f"{checkpoint}: the policy does not observe {OBJECT_STATE!r}")
    policy = load_policy(ckpt, cfg, source=str(checkpoint))
    policy.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
    dataset = instantiate(cfg.task.dataset)
    windows_from = dataset.get_validation_dataset() if split == "val" else dataset
    store = dataset.replay_buffer
    action, object_state = np.asarray(store[ACTION][:]), np.asarray(store[OBJECT_STATE][:])
    ends = np.asarray(store.episode_ends)
    closes = close_steps(action, ends, arm)
    rows = []
    for offset in offsets:
        windows = _windows_at(windows_from, closes + offset)[:10]
        if not windows:
            raise ValueError(f"no {split} window at offset {offset} from the {arm} close")
        samples = [windows_from[i] for i in windows]
        obs = {k: torch.stack([s["obs"][k] for s in samples]) for k in samples[0]["obs"]}
        response = policy_response(policy, obs, arm, shift, num_inference_steps)
        last = policy.n_action_steps - 1
        recorded = np.stack([s["action"][policy.n_obs_steps - 1 + last] for s in samples])
        error = np.linalg.norm(response["base"] - hand_xy(recorded[:, arm_joint_slice(arm)],
                                                          arm), axis=1)
        rows.append({
            "offset": int(offset),
            "episodes": len(windows),
            "policy_gain": float(np.mean(response["gain"])),
            "demonstration_gain": demonstration_gain(action, object_state, ends, arm,
                                                     offset + last),
            "hand_error_mm_median": float(np.median(error) * 1000.0),
        })
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| steps from close | episodes | policy gain | demonstrations' gain | "
             "hand error, median [mm] |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['offset']:+d} | {r['episodes']} | {r['policy_gain']:.2f} | "
                     f"{r['demonstration_gain']:.2f} | {r['hand_error_mm_median']:.1f} |")
    return "\n".join(lines)


def _run(argv: list[str]) -> str:
    path, opts, _ = parse_path_and_options(argv, OPTIONS)
    rows = object_sensitivity(
        path, dataset_path=opts.get("dataset"), arm=opts.get("arm", "right"),
        offsets=[int(v) for v in opts.get("offsets", "-30,-15,-6").split(",")],
        shift=float(opts.get("shift", 0.03)),
        num_inference_steps=int(opts.get("num_inference_steps", 10)),
        split=opts.get("split", "val"),
    )
    if "json" in opts:
        Path(opts["json"]).write_text(json.dumps(rows, indent=2) + "\n")
    return format_table(rows)


def main(argv: Sequence[str] | None = None) -> int:
    return run_command("object_sensitivity", __doc__, argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
