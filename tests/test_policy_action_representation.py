"""action_representation: relative joint targets in training, absolute ones out of the policy."""

import numpy as np
import pytest
import torch
from helpers import compose_config, run_script, seeded, tiny_policy, tiny_scheduler

from diffpour.common.checkpoint import load_checkpoint
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
from diffpour.model.common.action_representation import (
    check_action_representation,
    to_absolute,
    to_relative,
)
from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffpour.policy.loading import config_from_checkpoint
from diffpour.real_world.serving.loading import load_policy_from_checkpoint
from diffpour.workspace.evaluate import evaluate

JOINTS = 14
META = {
    "obs": {
        "robot_state": {"shape": [16], "type": "low_dim"},
        "joint_torque": {"shape": [14], "type": "low_dim"},
    },
    "action": {"shape": [16], "joint_dims": JOINTS},
}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_policy(representation="relative", prediction_type="sample"):
    return tiny_policy(META, tiny_scheduler("ddpm", prediction_type), seed=0,
                       action_representation=representation)


def test_round_trip_leaves_grippers_untouched():
    g = seeded(0)
    action, state = torch.randn(4, 8, 16, generator=g), torch.randn(4, 16, generator=g)
    relative = to_relative(action, state, JOINTS)
    expected_joints = action[..., :JOINTS] - state[:, None, :JOINTS]
    torch.testing.assert_close(relative[..., :JOINTS], expected_joints)
    assert torch.equal(relative[..., JOINTS:], action[..., JOINTS:])
    back = to_absolute(relative, state, JOINTS)
    torch.testing.assert_close(back, action, rtol=0, atol=1e-6)  # float32: up to one ulp
    assert torch.equal(back[..., JOINTS:], action[..., JOINTS:])
    double = action.double()
    assert torch.equal(to_absolute(to_relative(double, state, JOINTS), state, JOINTS), double)


def test_bad_settings_are_refused_with_the_key_and_the_allowed_values():
    with pytest.raises(ValueError, match=r"policy: action_representation must be one of "
                       r"\('absolute', 'relative'\), found 'delta'"):
        make_policy("delta")
    no_state = {"obs": {"joint_torque": META["obs"]["joint_torque"]}, "action": META["action"]}
    with pytest.raises(ValueError, match=r"'relative' needs 'robot_state' among the observation"):
        check_action_representation("relative", no_state)
    assert check_action_representation("absolute", no_state) == 0
    no_joints = {**META, "action": {"shape": [16]}}
    with pytest.raises(ValueError, match=r"needs shape_meta.action.joint_dims"):
        check_action_representation("relative", no_joints)
    assert check_action_representation("relative", META) == JOINTS


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("rel") / "synthetic.zarr"
    return write_synthetic_pouring_dataset(
        path, n_episodes=6, episode_length=30, image_shape=(12, 16), cameras=("camera_0",),
        seed=1,
    )


def test_normalizer_is_fitted_on_relative_chunks_of_training_episodes(store):
    kwargs = dict(val_ratio=0.34, seed=5, horizon=8, n_obs_steps=3, n_action_steps=6)
    absolute = PouringImageDataset(store, META, **kwargs)
    relative = PouringImageDataset(store, META, action_representation="relative", **kwargs)
    # Samples keep the absolute targets: the policy converts.
    assert torch.equal(relative[17]["action"], absolute[17]["action"])

    def relative_chunks(dataset):
        samples = [dataset[i] for i in range(len(dataset))]
        action = torch.stack([s["action"] for s in samples])
        state = torch.stack([s["obs"]["robot_state"][2] for s in samples])  # step To - 1
        return to_relative(action, state, JOINTS).reshape(-1, 16)

    fitted = relative.get_normalizer()["action"]
    train = relative_chunks(relative)
    torch.testing.assert_close(fitted.input_min, train.min(0).values)
    torch.testing.assert_close(fitted.input_max, train.max(0).values)
    # Only the training episodes count.
    every = torch.cat([train, relative_chunks(relative.get_validation_dataset())])
    assert (every.max(0).values > train.max(0).values).any()
    # Joint stats differ from the absolute ones (a smaller range); grippers are the same.
    absolute_fit = absolute.get_normalizer()["action"]
    width = fitted.input_max - fitted.input_min
    absolute_width = absolute_fit.input_max - absolute_fit.input_min
    assert (width[:JOINTS] < absolute_width[:JOINTS]).all()
    torch.testing.assert_close(fitted.input_max[JOINTS:], absolute_fit.input_max[JOINTS:])

    no_state = {"obs": {"joint_torque": META["obs"]["joint_torque"]}, "action": META["action"]}
    with pytest.raises(ValueError, match=r"dataset .*synthetic.zarr: action_representation="
                       r"'relative' needs 'robot_state'"):
        PouringImageDataset(store, no_state, action_representation="relative")


def test_policy_returns_current_joints_when_it_predicts_zero_offset():
    g = seeded(3)
    obs = {"robot_state": torch.randn(2, 3, 16, generator=g),
           "joint_torque": torch.randn(2, 3, 14, generator=g)}
    for representation in ("relative", "absolute"):
        policy = make_policy(representation)
        normalizer = LinearNormalizer()
        normalizer.fit({k: v.reshape(-1, v.shape[-1]) for k, v in obs.items()})
        normalizer["action"] = SingleFieldLinearNormalizer.create_identity()
        policy.set_normalizer(normalizer)
        conv = policy.model.final_conv[1]  # the model predicts the clean sample 0 ...
        torch.nn.init.zeros_(conv.weight)
        torch.nn.init.zeros_(conv.bias)
        out = policy.eval().predict_action(obs, generator=seeded(0), num_inference_steps=4)
        expected = torch.zeros(2, 8, 16)
        if representation == "relative":  # ... a zero offset from the current joint state
            expected[..., :JOINTS] = obs["robot_state"][:, None, -1, :JOINTS]
        torch.testing.assert_close(out["action_pred"], expected)
        torch.testing.assert_close(out["action"], expected[:, 2:8])


@pytest.mark.slow
def test_policy_overfits_relative_targets_and_returns_absolute_ones(overfit):
    policy = make_policy("relative")
    g = seeded(1)
    state = torch.rand(4, 3, 16, generator=g) * 2 - 1
    torque = torch.randn(4, 3, 14, generator=g) * 5
    phase = torch.linspace(0, 1, 8)[None, :, None] * 3 + torch.arange(16)[None, None, :] * 0.3
    action = state[:, -1:, :] + 0.5 * torch.sin(phase)  # absolute, distinct per window
    normalizer = LinearNormalizer()
    normalizer.fit({"robot_state": state, "joint_torque": torque,
                    "action": to_relative(action, state[:, -1], JOINTS)})
    policy.set_normalizer(normalizer)
    batch = {"obs": {"robot_state": state.repeat(8, 1, 1), "joint_torque": torque.repeat(8, 1, 1)},
             "action": action.repeat(8, 1, 1)}
    losses = overfit(policy, batch, 120)
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert end < start / 5, (start, end)
    pred = policy.eval().predict_action(batch["obs"], generator=seeded(0))["action_pred"]
    error = (pred[:4] - action).abs().mean()
    assert error < 0.1 * (action - action.mean(0)).abs().mean(), error


@pytest.mark.slow
def test_train_py_records_relative_and_eval_and_serving_load_it(store, tmp_path):
    run_dir = tmp_path / "run"
    run_script("train.py", "+experiment=tiny", "action_representation=relative",
               "task=kuka_pouring", "obs=single_view", f"task.dataset_path={store}",
               "task.image_shape=[3,12,16]", "crop_shape=[10,14]", "training.num_epochs=1",
               "logging.mode=disabled", f"hydra.run.dir={run_dir}")
    path = run_dir / "checkpoints" / "latest.ckpt"
    checkpoint = load_checkpoint(path)
    stored = config_from_checkpoint(checkpoint, resolved=True)
    assert stored.action_representation == "relative"
    assert stored.policy.action_representation == "relative"

    # Served (and evaluated) from the checkpoint's config, not the config files' default.
    policy = load_policy_from_checkpoint(path, device="cpu").policy
    assert policy.action_representation == "relative"
    dataset = PouringImageDataset(store, stored.shape_meta, horizon=8, n_obs_steps=3)
    windows = [dataset[i]["obs"] for i in (0, 40)]
    obs = {k: torch.stack([w[k] for w in windows]) for k in ("camera_0", "robot_state")}
    out = policy.predict_action(obs, generator=seeded(0))
    cond = policy.encode_obs(policy.normalizer.normalize(obs))
    offset = policy.normalizer["action"].unnormalize(policy.conditional_sample(cond, seeded(0)))
    expected = to_absolute(offset, obs["robot_state"][:, -1], JOINTS)
    torch.testing.assert_close(out["action_pred"], expected)

    overrides = [f"checkpoint={path}", f"output_dir={tmp_path / 'eval'}"]
    log = evaluate(compose_config("eval", *overrides), overrides)
    assert log["metrics"]["offline/action_mse"] > 0
    refused = [*overrides, "action_representation=absolute"]
    with pytest.raises(ValueError, match=r"'action_representation': 'relative'"):
        evaluate(compose_config("eval", *refused), refused)
