"""Audit of the closed-loop execution path with an oracle policy (issue 12).

The oracle answers each ``predict_action`` with one demonstration's own recorded actions,
chosen as a perfectly trained policy would predict them: the training window that the real
dataset builds for the current step, cut by the policy's own execution slice. Rolled out by
SimPouringRunner on the demonstration's seed, it must command, step for step, what a direct
replay of the recorded actions commands: any off-by-one between training windows, the
observation history, the chunk slice and the executed steps shows up as a different
trajectory. Simulated pours are chaotic at the level of one grain (DESIGN.md), so the tests
compare the runner's rollout with a direct replay on this machine instead of asserting that
one seed succeeds.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TRAIN_CONFIG, compose_config

from diffpour.analysis.subtask_report import SUBTASKS
from diffpour.common.checkpoint import load_checkpoint
from diffpour.common.config import instantiate
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.env_runner.sim_pouring_runner import SimPouringRunner, make_pouring_env
from diffpour.model.vision.crop_randomizer import CropRandomizer
from diffpour.policy.diffusion_unet_hybrid_image_policy import execution_slice
from diffpour.policy.loading import config_from_checkpoint
from diffpour.sim.collect import ATTRS_KEY, collect_demonstrations
from diffpour.sim.pouring_env import PouringEnv
from diffpour.sim.subtasks import FAILURES
from diffpour.workspace.evaluate import evaluate
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    TrainDiffusionUnetHybridWorkspace,
)

pytestmark = pytest.mark.slow  # a simulated demonstration (minutes) and rollouts

SIZE = (48, 64)  # the tiny preset's camera size, so the demonstration also trains a checkpoint
FEW_GRAINS = {"n_grains": (30, 40)}
# What the task config's runner uses (terminate_on_failure) on the demonstration's scene.
RUNNER_ENV = {**FEW_GRAINS, "image_size": SIZE, "terminate_on_failure": True}
LOW_DIM_META = {
    "obs": {"robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"}},
    "action": {"shape": [16]},
}
CAMERA_META = {
    "obs": {**{f"camera_{i}": {"shape": [3, *SIZE], "type": "rgb"} for i in range(3)},
            **LOW_DIM_META["obs"]},
    "action": {"shape": [16]},
}
N_OBS, N_ACTION = 3, 6  # thesis defaults
STATE_TOL = 5e-3  # [rad] replaying float32-rounded commands vs the expert's float64 ones
SAME_TOL = 1e-6  # the same commands on the same machine


@dataclass
class Rollout:
    commands: list  # what env.step received
    states: np.ndarray  # (steps + 1, 16) robot_state from reset on
    torques: np.ndarray  # (steps + 1, 14)
    infos: list  # one per step

    def first_step(self, label: str) -> int | None:
        """The first step after which a subtask or failure label is set."""
        for k, info in enumerate(self.infos):
            if info["subtasks"].get(label) or info["failures"].get(label):
                return k
        return None


@dataclass
class Demo:
    path: Path
    seed: int
    episode: dict  # the stored arrays
    expert: Rollout  # what the scripted expert did while it was collected


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One scripted demonstration, collected with the env's reset and step recorded."""
    path = tmp_path_factory.mktemp("oracle") / "demo.zarr"
    episodes: dict[int, Rollout] = {}
    real_reset, real_step = PouringEnv.reset, PouringEnv.step

    def reset(env, seed=None):
        obs = real_reset(env, seed=seed)
        episodes[seed] = Rollout([], [obs["robot_state"]], [obs["joint_torque"]], [])
        env._recording = episodes[seed]
        return obs

    def step(env, action):
        out = real_step(env, action)
        rec = env._recording
        rec.commands.append(np.array(action, copy=True))
        rec.states.append(out[0]["robot_state"])
        rec.torques.append(out[0]["joint_torque"])
        rec.infos.append(out[4])
        return out

    with pytest.MonkeyPatch.context() as patch:  # n_workers=1 collects in this process
        patch.setattr(PouringEnv, "reset", reset)
        patch.setattr(PouringEnv, "step", step)
        summary = collect_demonstrations(path, n_episodes=1, n_workers=1, render_size=SIZE,
                                         env_kwargs=FEW_GRAINS, progress=False)
    assert summary["added"] == 1
    rb = ReplayBuffer.open(path)
    (seed,) = rb.attrs[ATTRS_KEY]["episode_seeds"]
    expert = episodes[seed]
    expert.states, expert.torques = np.stack(expert.states), np.stack(expert.torques)
    return Demo(path, seed, rb.get_episode(0), expert)


def replay(seed: int, commands: np.ndarray) -> Rollout:
    """Steps a fresh env, built as the runner builds it, with ``commands`` one by one."""
    env = make_pouring_env(**RUNNER_ENV)
    try:
        obs = env.reset(seed=seed)
        out = Rollout([], [obs["robot_state"]], [obs["joint_torque"]], [])
        for action in commands:
            obs, _, terminated, truncated, info = env.step(action)
            out.commands.append(action)
            out.states.append(obs["robot_state"])
            out.torques.append(obs["joint_torque"])
            out.infos.append(info)
            if terminated or truncated:
                break
    finally:
        env.close()
    out.states, out.torques = np.stack(out.states), np.stack(out.torques)
    return out


@pytest.fixture(scope="module")
def direct(demo) -> Rollout:
    """The stored actions replayed one by one (no runner, no policy interface)."""
    return replay(demo.seed, demo.episode["action"])


def perfect_commands(actions, first_target, n_action, n_latency, n_steps) -> np.ndarray:
    """What the robot gets each step from a policy that predicts the recorded actions.

    Each cycle starts at the step t of its observation: the arms hold the last target for
    ``n_latency`` steps (inference time), then execute the recorded actions of steps
    ``t + n_latency ...`` for ``n_action`` steps (the last one repeated past the end).
    """
    out, last, t = [], np.asarray(first_target, np.float32), 0
    while len(out) < n_steps:
        out += [last] * n_latency
        chunk = [actions[min(t + n_latency + k, len(actions) - 1)] for k in range(n_action)]
        out += chunk
        last = chunk[-1]
        t += n_latency + n_action
    return np.stack(out[:n_steps])


class ReplayOracle:
    """A stand-in policy that predicts one demonstration's recorded actions.

    At step t it returns the executed slice (the real policy's ``execution_slice``) of the
    training window whose observations end at t, as the real dataset builds it. It counts t
    itself: each call advances the steps the runner executes per chunk. Every observation
    history it receives is kept for the checks.
    """

    device = torch.device("cpu")

    def __init__(self, dataset: PouringImageDataset):
        self.dataset = dataset
        self.steps = execution_slice(dataset.n_obs_steps, dataset.n_action_steps,
                                     dataset.n_latency_steps)
        self.t = 0
        self.calls: list[tuple[int, dict, dict]] = []  # (t, obs given, training window)

    def eval(self):
        return self

    def predict_action(self, obs_dict, num_inference_steps=None):
        ds = self.dataset
        window_start = ds.sampler.indices[:, 2]  # one episode: offset of each window
        (idx,) = np.flatnonzero(window_start == self.t - (ds.n_obs_steps - 1))
        sample = ds[idx]
        seen = {key: value[0].numpy().copy() for key, value in obs_dict.items()}
        self.calls.append((self.t, seen, sample["obs"]))
        self.t += ds.n_latency_steps + ds.n_action_steps
        return {"action": sample["action"][None, self.steps]}


def run_oracle(demo, tmp_path, horizon, n_latency, max_steps, shape_meta=LOW_DIM_META):
    # Frames leave the loader as bytes, as the task config has it.
    dataset = PouringImageDataset(demo.path, shape_meta, horizon=horizon, n_obs_steps=N_OBS,
                                  n_action_steps=N_ACTION, n_latency_steps=n_latency,
                                  rgb_dtype="uint8")
    oracle = ReplayOracle(dataset)
    runner = SimPouringRunner(tmp_path, shape_meta, n_obs_steps=N_OBS,
                              n_action_steps=N_ACTION, n_latency_steps=n_latency, n_trials=1,
                              seed_start=demo.seed, max_steps=max_steps, n_workers=1,
                              n_videos=0, env_kwargs=RUNNER_ENV, show_progress=False)
    runner.run(oracle)
    (trial,) = runner.last_summary["trials"]
    return oracle, trial


def assert_runner_matches(oracle, trial, reference: Rollout, n_latency):
    """The runner's rollout is the reference rollout: same observations, same outcome."""
    steps = len(reference.infos)
    assert trial["steps"] == steps
    assert len(oracle.calls) == -(-steps // (n_latency + N_ACTION))
    for t, seen, _ in oracle.calls:
        # The history ends at step t; before the first step it repeats the first frame.
        history = np.clip(np.arange(t - N_OBS + 1, t + 1), 0, None)
        np.testing.assert_allclose(seen["robot_state"], reference.states[history],
                                   atol=SAME_TOL, rtol=0, err_msg=f"robot_state at t={t}")
        np.testing.assert_allclose(seen["joint_torque"], reference.torques[history],
                                   atol=SAME_TOL, rtol=0, err_msg=f"joint_torque at t={t}")
    final = reference.infos[-1]
    assert {name: trial[name] for name in SUBTASKS} == final["subtasks"]
    assert trial["grains"] == final["grains"]
    expected_mode = final["failure_mode"]
    if expected_mode == "none" and not final["success"]:
        expected_mode = "timeout"
    assert trial["failure_mode"] == expected_mode


def test_recorded_action_is_the_command_sent_at_that_step(demo, direct):
    ep, expert = demo.episode, demo.expert
    n = len(ep["action"])
    # Step t stores the observation the command was chosen from and that command.
    assert len(expert.commands) == n
    np.testing.assert_array_equal(ep["action"], np.stack(expert.commands).astype(np.float32))
    np.testing.assert_array_equal(ep["robot_state"], expert.states[:n])
    np.testing.assert_array_equal(ep["joint_torque"], expert.torques[:n])
    # Replaying the stored commands one by one reproduces the stored states ...
    m = min(n, len(direct.states))
    assert m > 100
    np.testing.assert_allclose(direct.states[:m], ep["robot_state"][:m], atol=STATE_TOL, rtol=0)
    # ... where one step of shift would not.
    shifted = np.abs(direct.states[1:m] - ep["robot_state"][: m - 1]).max()
    assert shifted > 3 * STATE_TOL


def test_a_successful_demonstration_fires_no_failure_label(demo, direct):
    """A trial ends at its first failure label: an expert's success must raise none, and
    replaying it under the runner's settings must reach both grasps before any label."""
    expert = demo.expert
    assert expert.infos[-1]["success"]
    fired = {name: expert.first_step(name) for name in FAILURES}
    assert all(step is None for step in fired.values()), fired
    order = [expert.first_step(name) for name in SUBTASKS]
    assert None not in order and order == sorted(order)
    failures = [s for s in (direct.first_step(name) for name in FAILURES) if s is not None]
    for name in ("right_grasp", "left_grasp"):
        reached = direct.first_step(name)
        assert reached is not None and all(reached < s for s in failures), (name, failures)


def test_oracle_through_the_runner_replays_the_demonstration(demo, direct, tmp_path):
    ep = demo.episode
    n = len(ep["action"])
    commands = perfect_commands(ep["action"], ep["robot_state"][0], N_ACTION, 0, n)
    np.testing.assert_array_equal(commands, ep["action"])  # no latency: every stored action
    oracle, trial = run_oracle(demo, tmp_path, horizon=8, n_latency=0, max_steps=n,
                               shape_meta=CAMERA_META)
    assert_runner_matches(oracle, trial, direct, n_latency=0)
    # The grasp trace: the expert closes each gripper centred on its container (the open jaw
    # clears the target's wall by 10 mm a side), before pushing it away.
    for arm in ("right", "left"):
        grasp = trial["grasp"][arm]
        assert grasp["close_step"] is not None, arm
        assert grasp["axis_distance_at_close"] < 0.01, (arm, grasp)
        assert grasp["shift_at_close"] < 0.01, (arm, grasp)
    assert trial["grasp"]["right"]["close_step"] < trial["grasp"]["left"]["close_step"]
    assert trial["failure"] is None  # the demonstration fired no failure label
    # What the runner shows the policy at t is the training window of t (recorded obs,
    # first frame repeated before the episode), images as the policy normalizes them.
    normalizer = oracle.dataset.get_normalizer()
    for t, seen, window in oracle.calls:
        np.testing.assert_allclose(seen["robot_state"], window["robot_state"].numpy(),
                                   atol=STATE_TOL, rtol=0, err_msg=f"t={t}")
        for key in ("camera_0", "camera_1", "camera_2"):
            shown = normalizer[key].normalize(torch.from_numpy(seen[key]))
            trained = normalizer[key].normalize(window[key])
            # The runner passes renders through the store's JPEG codec, so the very same
            # state (t=0) gives the very same frame; later, replayed states differ from the
            # recorded ones in the last bits. Swapped colour channels or a mirrored view
            # differ by 0.02-0.1, a wrong scale by ~0.5.
            bound = 1e-6 if t == 0 else 0.03
            assert (shown - trained).abs().mean() < bound, (key, t)
    assert trial["right_grasp"] and trial["left_grasp"]


def test_oracle_through_the_runner_with_latency(demo, tmp_path):
    """One latency step: each cycle holds the last target for a step, then executes the
    recorded actions from t + 1 on. The recorded action of the held step is never sent, so
    this replays a slightly different trajectory than the demonstration's; it must be the
    one a direct replay of exactly those commands gives. The horizon grows to 9 to fit
    n_obs_steps - 1 + n_latency_steps + n_action_steps."""
    ep, n_steps = demo.episode, 70  # ten cycles of 7 steps, through the right grasp
    commands = perfect_commands(ep["action"], ep["robot_state"][0], N_ACTION, 1, n_steps)
    reference = replay(demo.seed, commands)
    assert np.abs(reference.states[-1] - reference.states[0]).max() > 0.1  # the arms moved
    oracle, trial = run_oracle(demo, tmp_path, horizon=9, n_latency=1, max_steps=n_steps)
    assert_runner_matches(oracle, trial, reference, n_latency=1)


def test_eval_rolls_out_ema_weights_with_the_checkpoint_normalizer_and_centre_crops(
    demo, tmp_path, monkeypatch, one_torch_thread
):
    train_cfg = compose_config(
        TRAIN_CONFIG, "task=sim_pouring", "+experiment=tiny", f"task.dataset_path={demo.path}",
        "task.dataset.n_demonstrations=1", "logging.mode=disabled",
        "training.num_epochs=1", "training.rollout_every=1000",
    )
    TrainDiffusionUnetHybridWorkspace(train_cfg, output_dir=tmp_path / "run").run()
    path = tmp_path / "run" / "checkpoints" / "latest.ckpt"
    checkpoint = load_checkpoint(path)

    given = []
    real_run = SimPouringRunner.run

    def recording_run(runner, policy):
        given.append((policy, [m for m in policy.modules() if m.training]))
        return real_run(runner, policy)

    monkeypatch.setattr(SimPouringRunner, "run", recording_run)
    overrides = [f"checkpoint={path}", f"output_dir={tmp_path / 'eval'}", "n_trials=1",
                 "task.eval_runner.max_steps=6", "task.eval_runner.n_videos=0",
                 "task.eval_runner.n_workers=1"]
    eval_cfg = compose_config("eval", *overrides)
    log = evaluate(eval_cfg, overrides)
    assert log["use_ema"] and log["trials"][0]["steps"] == 6

    (policy, training_modules), = given
    assert training_modules == []  # eval mode everywhere, before the runner sets it
    state = policy.state_dict()
    ema, raw = checkpoint.state["ema_model"], checkpoint.state["model"]
    assert state.keys() == ema.keys()
    assert all(torch.equal(state[k].cpu(), ema[k]) for k in state)
    assert any(not torch.equal(ema[k], raw[k]) for k in ema), "EMA and raw weights differ"
    # The normalizer is the one fitted on the training data, stored with the weights.
    cfg = config_from_checkpoint(checkpoint, resolved=True)
    fitted = instantiate(cfg.task.dataset).get_normalizer().state_dict()
    assert fitted and all(torch.equal(state[f"normalizer.{k}"].cpu(), v)
                          for k, v in fitted.items())
    # Crops are centred, identically on every call.
    crops = [m for m in policy.modules() if isinstance(m, CropRandomizer)]
    assert crops
    x = torch.rand(4, 3, *SIZE)
    for crop in crops:
        top, left = (SIZE[0] - crop.crop_h) // 2, (SIZE[1] - crop.crop_w) // 2
        centre = x[:, :, top : top + crop.crop_h, left : left + crop.crop_w]
        assert torch.equal(crop(x), centre) and torch.equal(crop(x), centre)
