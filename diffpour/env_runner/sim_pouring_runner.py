"""Closed-loop evaluation of a policy in the simulated pouring task.

Execution follows the robot: the policy sees the last ``n_obs_steps`` observations, predicts
a chunk, and ``n_action_steps`` of it are executed before the next inference. With
``n_latency_steps`` > 0 the arms hold their last target for that many control steps before
the chunk starts (the time inference takes on the robot); the policy already skips those
steps at the start of its chunk.

Rendered frames go through the codec the training frames were stored with
(``frame_codec``: JPEG, the collection's default), so the policy sees the same compression
artefacts in rollouts as in training. The rest of the observation (derived keys, the torque
representation, the history padded at an episode's start, the batch of tensors) is built by
the policy's :class:`~diffpour.dataset.obs_adapter.ObservationAdapter`, as in training, one
episode per trial: ``pour_progress`` follows each trial's steps with the action executed
before each (:mod:`diffpour.dataset.progress_obs`), with the policy's settings, which must be
those this runner's simulator records.

With ``safety`` enabled (the robot's action filter, conf/safety/iiwa7.yaml, at the
simulator's control rate), every executed target passes the filter first, as it would on the
robot; its interventions are counted per trial and in all (``safety`` in rollout_log.json and
eval_log.json). Off by default: the rollouts then command exactly what the policy predicts.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import tqdm

from diffpour.analysis.subtask_report import (
    SUBTASKS,
    failure_mode_counts,
    format_subtask_table,
    subtask_counts,
)
from diffpour.common.codecs import jpeg_codec
from diffpour.common.schema import CAMERAS, GRIPPERS
from diffpour.dataset.obs_adapter import EpisodeObserver, ObservationAdapter, ObservationHistory
from diffpour.dataset.progress_obs import (
    PREVIOUS_ACTION,
    contradictions,
    progress_settings,
    simulator_settings,
)
from diffpour.env_runner.base_runner import BaseRunner
from diffpour.env_runner.env_workers import EnvWorkerPool
from diffpour.env_runner.failure_diagnostics import FailureTrace
from diffpour.env_runner.failure_diagnostics import summarize as summarize_failures
from diffpour.env_runner.grasp_diagnostics import GraspTrace
from diffpour.env_runner.grasp_diagnostics import summarize as summarize_grasps
from diffpour.safety.action_safety import ActionSafetyConfig, ActionSafetyFilter, combine_reports

VIDEO_KEYS = CAMERAS
FRAME_CODECS = {"jpeg": jpeg_codec, "none": None}


def make_pouring_env(**env_kwargs):
    """Module-level factory so worker processes can build the env from pickled kwargs."""
    from diffpour.sim.pouring_env import PouringEnv

    return PouringEnv(**env_kwargs)


@dataclass
class _Trial:
    index: int
    seed: int
    history: ObservationHistory
    episode: EpisodeObserver
    record: bool
    steps: int = 0
    latencies_s: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    last_info: dict[str, Any] = field(default_factory=dict)
    last_target: np.ndarray | None = None
    grasp: GraspTrace = field(default_factory=GraspTrace)
    failure: FailureTrace = field(default_factory=FailureTrace)
    safety: ActionSafetyFilter | None = None


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """RGB frames -> mp4 (OpenCV's mp4v encoder, available without extra packages)."""
    if not frames:
        return
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


class SimPouringRunner(BaseRunner):
    """Rolls a policy out on fixed evaluation seeds and scores the thesis's subtasks.

    Seeds start at ``seed_start``, far from the seeds demonstrations are collected on, so
    evaluation scenes are never training scenes.

    The observations are built by the adapter the policy carries (``policy.obs_adapter``,
    what it was trained with; its gravity model with the simulator's grippers, which the
    simulated arms hold); for a policy without one, by the adapter of ``shape_meta``,
    ``n_obs_steps``, ``torque_representation`` and ``progress`` (``pour_progress``'s
    settings, completed by what the simulator records).
    """

    def __init__(
        self,
        output_dir: str | os.PathLike,
        shape_meta: dict,
        n_obs_steps: int,
        n_action_steps: int,
        n_latency_steps: int = 0,
        n_trials: int = 20,
        seed_start: int = 1_000_000,
        max_steps: int = 900,
        n_workers: int = 2,
        n_videos: int = 2,
        num_inference_steps: int | None = None,
        env_kwargs: dict | None = None,
        torque_representation: str = "raw",
        frame_codec: str = "jpeg",
        show_progress: bool = True,
        safety: dict | ActionSafetyConfig | None = None,
        progress: dict | None = None,
        keep_failure_poses: bool = False,
    ):
        super().__init__(output_dir)
        self.keep_failure_poses = bool(keep_failure_poses)
        self.env_kwargs = dict(env_kwargs or {})
        self.obs_adapter = ObservationAdapter(shape_meta, n_obs_steps, torque_representation)
        if self.obs_adapter.observes_progress:
            settings = progress_settings(progress, simulator_settings(self.env_kwargs),
                                         "the simulator (env_kwargs)")
            self.obs_adapter = dataclasses.replace(self.obs_adapter, progress=settings)
        self.specs = self.obs_adapter.specs
        self.n_obs_steps = int(n_obs_steps)
        self.n_action_steps = int(n_action_steps)
        self.n_latency_steps = int(n_latency_steps)
        self.n_trials = int(n_trials)
        self.seed_start = int(seed_start)
        self.max_steps = int(max_steps)
        self.n_workers = max(1, min(int(n_workers), self.n_trials))
        self.n_videos = int(n_videos)
        self.num_inference_steps = num_inference_steps
        rgb = [spec.shape[1:] for spec in self.specs if spec.type == "rgb"]
        if rgb:  # render at the size the policy takes, so no frame is resized per step
            self.env_kwargs.setdefault("image_size", tuple(rgb[0]))
        self.video_fps = float(self.env_kwargs.get("control_hz", 10.0))
        safety = None if safety is None else ActionSafetyConfig.from_config(safety)
        # The step limits are per period of the simulator's control rate.
        self.safety = (dataclasses.replace(safety, control_hz=self.video_fps)
                       if safety is not None and safety.enabled else None)
        self.show_progress = show_progress
        if frame_codec not in FRAME_CODECS:
            raise ValueError(f"SimPouringRunner frame_codec must be one of "
                             f"{sorted(FRAME_CODECS)}, found {frame_codec!r}")
        make_codec = FRAME_CODECS[frame_codec]
        self.frame_codec = make_codec() if make_codec else None
        self.rgb_keys = [spec.key for spec in self.specs if spec.type == "rgb"]

    # -- observation handling -----------------------------------------------------------
    def _policy_adapter(self, policy) -> ObservationAdapter:
        """The adapter the policy was trained with, else the runner's own."""
        adapter = getattr(policy, "obs_adapter", None)
        if adapter is None:
            return self.obs_adapter
        if (adapter.specs, adapter.n_obs_steps) != (self.specs, self.n_obs_steps):
            raise ValueError(
                f"the policy observes {[(s.key, s.shape) for s in adapter.specs]} over "
                f"{adapter.n_obs_steps} steps; this runner renders "
                f"{[(s.key, s.shape) for s in self.specs]} over {self.n_obs_steps}"
            )
        if adapter.observes_progress:
            wrong = contradictions(adapter.progress, simulator_settings(self.env_kwargs),
                                   "this runner's simulator (env_kwargs)")
            if wrong:
                raise ValueError(f"the policy's pour_progress reads torque recorded otherwise "
                                 f"than it is simulated here: {'; '.join(wrong)}")
        # The simulated arms hold the simulator's grippers, whatever the training robot held.
        return dataclasses.replace(adapter, tool=None)

    def _observe(self, obs: dict[str, Any], episode: EpisodeObserver | None = None
                 ) -> dict[str, Any]:
        """The observation as the policy was trained on it: frames through the storage
        codec, then the conversion of the trial's ``episode`` (None: the runner's own
        adapter's, for one step without the steps before)."""
        if self.frame_codec is not None:
            codec = self.frame_codec
            obs = {**obs, **{k: np.asarray(codec.decode(codec.encode(obs[k])))
                             for k in self.rgb_keys}}
        if episode is None:
            return self.obs_adapter.observe(obs)
        return episode.observe(obs)

    def _start(self, pool: EnvWorkerPool, assignments: dict[int, _Trial]) -> None:
        first = pool.reset({w: t.seed for w, t in assignments.items()})
        for w, trial in assignments.items():
            # An episode's first step ends no control period: the arms hold where they are.
            start = {**first[w], PREVIOUS_ACTION: first[w]["robot_state"]}
            obs = self._observe(start, trial.episode)
            trial.history.extend([obs])  # the first step fills the history
            trial.last_target = np.asarray(obs["robot_state"], dtype=np.float32).copy()
            if self.safety is not None:
                trial.safety = ActionSafetyFilter(self.safety)
                trial.safety.reset(obs["robot_state"])
            if trial.record:
                trial.frames.append(np.concatenate([obs[k] for k in VIDEO_KEYS], axis=1))

    def _outcome(self, trial: _Trial) -> dict[str, Any]:
        info = trial.last_info
        subtasks = info.get("subtasks", {})
        if subtasks.get("success", False):
            failure_mode = "none"
        else:  # a trial that reached max_steps without a failure label timed out
            failure_mode = info.get("failure_mode", "none")
            if failure_mode == "none":
                failure_mode = "timeout"
                trial.failure.finish(trial.steps - 1, info)
        return {
            "trial": trial.index,
            "seed": trial.seed,
            **{name: bool(subtasks.get(name, False)) for name in SUBTASKS},
            "failure_mode": failure_mode,
            "steps": trial.steps,
            "inference_latency_s": trial.latencies_s,
            "grains": info.get("grains", {}),
            "grasp": trial.grasp.as_dict(),
            "failure": trial.failure.as_dict(),
            **({"safety": trial.safety.report()} if trial.safety is not None else {}),
        }

    # -- main loop ---------------------------------------------------------------------
    @torch.inference_mode()
    def run(self, policy) -> dict[str, float]:
        policy.eval()
        adapter = self._policy_adapter(policy)
        out_dir = Path(self.output_dir)
        video_dir = out_dir / "videos"
        if self.n_videos > 0:
            video_dir.mkdir(parents=True, exist_ok=True)
        pending = deque(
            _Trial(k, self.seed_start + k, adapter.new_history(), adapter.new_episode(),
                   k < self.n_videos, failure=FailureTrace(window=self.n_action_steps,
                                        keep_poses=self.keep_failure_poses))
            for k in range(self.n_trials)
        )
        results: list[dict[str, Any]] = []
        make_env = functools.partial(make_pouring_env, **self.env_kwargs)
        bar = tqdm.tqdm(
            total=self.n_trials, desc="Eval rollouts", leave=False, disable=not self.show_progress
        )
        with EnvWorkerPool(make_env, self.n_workers, video_keys=VIDEO_KEYS) as pool:
            active: dict[int, _Trial] = {}
            while pending or active:
                free = [w for w in range(len(pool)) if w not in active]
                starting = {w: pending.popleft() for w in free if pending}
                if starting:
                    self._start(pool, starting)
                    active.update(starting)
                workers = sorted(active)
                batch = adapter.batch([active[w].history for w in workers], policy.device)
                tic = time.perf_counter()
                action = policy.predict_action(
                    batch, num_inference_steps=self.num_inference_steps
                )["action"]
                latency = time.perf_counter() - tic
                action = action.float().cpu().numpy()
                chunks = {}
                for row, w in enumerate(workers):
                    trial = active[w]
                    trial.latencies_s.append(latency)
                    hold = np.repeat(trial.last_target[None], self.n_latency_steps, axis=0)
                    chunk = np.concatenate([hold, action[row]], axis=0)
                    budget = self.max_steps - trial.steps
                    chunks[w] = chunk[:budget]
                    trial.last_target = action[row, -1]
                    if trial.safety is not None:
                        chunks[w] = trial.safety.filter_chunk(chunks[w])
                        trial.last_target = trial.safety.last_target
                reports = pool.execute(chunks, {w: active[w].record for w in workers})
                for w, report in reports.items():
                    trial = active[w]
                    stepped = zip(report.observations, report.infos, strict=True)
                    for k, (o, info) in enumerate(stepped):
                        trial.grasp.update(trial.steps + k, o["robot_state"][GRIPPERS], info)
                        trial.failure.update(trial.steps + k, info)
                    trial.steps += len(report.observations)
                    # Each step with the action executed before it (a trial that ends stops
                    # its chunk early).
                    executed = zip(report.observations, chunks[w], strict=False)
                    trial.history.extend(self._observe({**o, PREVIOUS_ACTION: a}, trial.episode)
                                         for o, a in executed)
                    trial.frames.extend(report.frames)
                    if report.infos:
                        trial.last_info = report.infos[-1]
                    if report.done or trial.steps >= self.max_steps:
                        results.append(self._outcome(trial))
                        if trial.record:
                            write_video(
                                video_dir / f"trial_{trial.index:03d}_seed_{trial.seed}.mp4",
                                trial.frames,
                                self.video_fps,
                            )
                        del active[w]
                        bar.update(1)
        bar.close()
        results.sort(key=lambda r: r["trial"])
        return self._summarize(results, out_dir)

    def _summarize(self, results: list[dict[str, Any]], out_dir: Path) -> dict[str, float]:
        counts = subtask_counts(results)
        latencies = np.concatenate([r["inference_latency_s"] for r in results])
        log = {f"test/{name}_rate": counts[name] / len(results) for name in SUBTASKS}
        # A graded score: the fraction of the four subtasks reached, averaged over trials.
        log["test/mean_score"] = float(
            np.mean([sum(r[name] for name in SUBTASKS) / len(SUBTASKS) for r in results])
        )
        log["test/inference_latency_median_s"] = float(np.median(latencies))
        safety = combine_reports([r["safety"] for r in results if "safety" in r])
        if safety:
            log["test/safety_intervened_step_rate"] = (
                safety["intervened_steps"] / max(1, safety["steps"])
            )
        out_dir.mkdir(parents=True, exist_ok=True)
        summary = {
            "n_trials": len(results),
            "subtask_counts": counts,
            "failure_modes": failure_mode_counts(results),
            "grasp": summarize_grasps(r["grasp"] for r in results),
            "failure_stages": summarize_failures(r["failure"] for r in results),
            **({"safety": safety} if safety else {}),
            "metrics": log,
            "trials": results,
        }
        (out_dir / "rollout_log.json").write_text(json.dumps(summary, indent=2))
        table = format_subtask_table({"policy": results})
        (out_dir / "subtask_table.md").write_text(table)
        self.last_summary = summary
        if self.show_progress:
            tqdm.tqdm.write(f"Subtask success over {len(results)} simulated trials:\n{table}")
        return log
