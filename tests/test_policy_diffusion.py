"""DiffusionUnetHybridImagePolicy: sampling, reproducibility, validation, training."""

import pytest
import torch
from helpers import IMAGE_META, seeded, tiny_policy
from helpers import tiny_scheduler as scheduler

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fitted_normalizer(shape_meta, seed=0):
    g = torch.Generator().manual_seed(seed)
    normalizer = LinearNormalizer()
    low_dim = {
        k: torch.randn(50, *m["shape"], generator=g) * 2 + 1
        for k, m in shape_meta["obs"].items()
        if m["type"] == "low_dim"
    }
    low_dim["action"] = torch.randn(50, 16, generator=g)
    normalizer.fit(low_dim)
    for key, meta in shape_meta["obs"].items():
        if meta["type"] == "rgb":
            normalizer[key] = SingleFieldLinearNormalizer.create_identity()
    return normalizer


def make_policy(noise_scheduler=None, n_latency_steps=0, n_action_steps=6, seed=0):
    policy = tiny_policy(IMAGE_META, noise_scheduler, "resnet18", crop_shape=(56, 72), seed=seed,
                         n_action_steps=n_action_steps, n_latency_steps=n_latency_steps)
    policy.set_normalizer(fitted_normalizer(IMAGE_META))
    return policy.eval()


def random_obs(batch=2, steps=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        k: torch.rand(batch, steps, *m["shape"], generator=g)
        for k, m in IMAGE_META["obs"].items()
    }


@pytest.mark.parametrize("kind, steps", [("ddpm", 100), ("ddpm", 20), ("ddim", 10)])
def test_sampling_gives_finite_actions_of_the_right_shape(kind, steps):
    policy = make_policy(scheduler(kind))
    out = policy.predict_action(random_obs(), generator=seeded(0), num_inference_steps=steps)
    assert out["action_pred"].shape == (2, 8, 16) and out["action"].shape == (2, 6, 16)
    assert torch.isfinite(out["action_pred"]).all()
    torch.testing.assert_close(out["action"], out["action_pred"][:, 2:8])
    assert len(policy.noise_scheduler.timesteps) == steps


def test_latency_shifts_the_executed_chunk():
    policy = make_policy(n_latency_steps=1, n_action_steps=4)
    out = policy.predict_action(random_obs(), generator=seeded(0), num_inference_steps=5)
    torch.testing.assert_close(out["action"], out["action_pred"][:, 3:7])
    with pytest.raises(ValueError, match="horizon 8 is too short"):
        make_policy(n_latency_steps=1, n_action_steps=6)


@pytest.mark.parametrize("kind", ["ddpm", "ddim"])
def test_same_generator_seed_gives_identical_samples(kind):
    policy = make_policy(scheduler(kind))
    obs = random_obs()
    first = policy.predict_action(obs, generator=seeded(7), num_inference_steps=10)["action_pred"]
    again = policy.predict_action(obs, generator=seeded(7), num_inference_steps=10)["action_pred"]
    other = policy.predict_action(obs, generator=seeded(8), num_inference_steps=10)["action_pred"]
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)


def golden_chunk() -> torch.Tensor:
    """``action[:, ::2, ::4]`` of the seeded policy's DDIM sample, 10 steps, on the seeded
    observation and noise generator: normalization, encoder, UNet, scheduler, unnormalization
    and the executed slice together."""
    policy = make_policy(scheduler("ddim"))
    out = policy.predict_action(random_obs(), generator=seeded(0), num_inference_steps=10)
    return out["action"][:, ::2, ::4]


# golden_chunk() on torch 2.13.0 (CPU) and diffusers of constraints.txt, rounded to 1e-5.
# After a change meant to alter the samples (or an upgrade that redraws the initial weights),
# regenerate it with
#   .venv/bin/python -c "import sys; sys.path.insert(0, 'tests'); import test_policy_diffusion
#   as t; print(t.golden_chunk().double().numpy().round(5).tolist())"
# and say in the commit why the values changed.
GOLDEN_CHUNK = [
    [[-2.31368, 2.20474, 1.77993, 1.97726],
     [-2.23832, -2.2038, -2.13163, -1.64842],
     [2.16901, -1.64054, 1.8778, 1.49688]],
    [[1.93269, 2.25657, 1.94016, 1.81885],
     [-0.78759, 0.6297, 1.96112, 1.82499],
     [-2.16844, -1.73156, 1.27392, -1.44726]],
]


@pytest.mark.parametrize("threads", [1, 2])
def test_predict_action_gives_the_golden_chunk(threads):
    # One and two threads split the float32 sums differently (up to ~5e-6 apart here): the
    # tolerance allows that and the rounding, while any change to the sampling path moves
    # the values by far more.
    torch.set_num_threads(threads)  # one_torch_thread restores the setting
    torch.testing.assert_close(golden_chunk(), torch.tensor(GOLDEN_CHUNK), rtol=0, atol=1e-4)


def test_extra_observation_steps_use_the_latest_ones():
    policy = make_policy()
    long_obs = random_obs(steps=5)
    last = {k: v[:, -3:] for k, v in long_obs.items()}
    a = policy.predict_action(long_obs, generator=seeded(1), num_inference_steps=5)["action"]
    b = policy.predict_action(last, generator=seeded(1), num_inference_steps=5)["action"]
    assert torch.equal(a, b)


def test_state_dict_round_trip_reproduces_predictions(tmp_path):
    policy = make_policy()
    path = tmp_path / "policy.pt"
    torch.save(policy.state_dict(), path)
    assert any(k.startswith("normalizer.") for k in policy.state_dict())

    # Different initial weights.
    fresh = tiny_policy(IMAGE_META, None, "resnet18", crop_shape=(56, 72), seed=123)
    fresh.load_state_dict(torch.load(path, weights_only=True), strict=True)
    fresh.eval()
    obs = random_obs()
    expected = policy.predict_action(obs, generator=seeded(3), num_inference_steps=5)["action"]
    found = fresh.predict_action(obs, generator=seeded(3), num_inference_steps=5)["action"]
    torch.testing.assert_close(found, expected)


def test_bad_inputs_raise_value_errors_naming_key_and_shapes():
    policy = make_policy()
    obs = random_obs()
    del obs["robot_state"]
    with pytest.raises(
        ValueError,
        match=r"missing key 'robot_state' \(expected shape "
        r"\(B, >=3, 16\)\)",
    ):
        policy.predict_action(obs)
    obs = random_obs()
    obs["camera_0"] = torch.rand(2, 3, 3, 48, 64)
    with pytest.raises(
        ValueError,
        match=r"obs_dict\['camera_0'\]: expected shape "
        r"\(B, >=3, 3, 64, 80\), found \(2, 3, 3, 48, 64\)",
    ):
        policy.predict_action(obs)
    obs = random_obs()
    obs["joint_torque"] = obs["joint_torque"][:, :2]
    with pytest.raises(
        ValueError,
        match=r"'joint_torque'\]: expected shape \(2, >=3, 14\), "
        r"found \(2, 2, 14\)",
    ):
        policy.predict_action(obs)
    obs = random_obs()
    obs["camera_0"] = (obs["camera_0"] * 255).to(torch.int16)
    with pytest.raises(ValueError, match="rgb must be uint8 or float in"):
        policy.predict_action(obs)
    # Camera bytes are accepted and read exactly like the same frames as floats in [0, 1].
    as_bytes = random_obs()
    as_bytes["camera_0"] = (as_bytes["camera_0"] * 255).to(torch.uint8)
    # The floats as the normalizer makes them (x * (1 / 255)): x / 255 differs in the last
    # bit for some bytes, which 100 denoising steps grew past 1e-5 on an AMD EPYC's kernels.
    as_floats = {**as_bytes, "camera_0": as_bytes["camera_0"].float() * (1.0 / 255.0)}
    from_bytes = policy.predict_action(as_bytes, generator=torch.Generator().manual_seed(0))
    from_floats = policy.predict_action(as_floats, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(from_bytes["action"], from_floats["action"])
    with pytest.raises(ValueError, match=r"num_inference_steps must be in \[1, 100\], found 0"):
        policy.predict_action(random_obs(), num_inference_steps=0)
    with pytest.raises(
        ValueError,
        match=r"batch\['action'\]: expected shape \(2, 8, 16\), "
        r"found \(2, 7, 16\)",
    ):
        policy.compute_loss({"obs": random_obs(), "action": torch.randn(2, 7, 16)})

    bare = tiny_policy(IMAGE_META, None, "resnet18", crop_shape=None)
    with pytest.raises(RuntimeError, match="set_normalizer"):
        bare.predict_action(random_obs())
    incomplete = fitted_normalizer(IMAGE_META)
    del incomplete.fields["joint_torque"]
    with pytest.raises(ValueError, match="normalizer has no field for \\['joint_torque'\\]"):
        bare.set_normalizer(incomplete)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_loss_trains_encoder_and_unet_and_honours_the_mask(prediction_type):
    policy = make_policy(scheduler("ddpm", prediction_type)).train()
    batch = {"obs": random_obs(batch=3), "action": torch.randn(3, 8, 16)}
    torch.manual_seed(5)
    loss = policy.compute_loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert policy.model.final_conv[1].weight.grad.abs().sum() > 0
    assert policy.obs_encoder.rgb_models["camera_0"].backbone.conv1.weight.grad.abs().sum() > 0

    torch.manual_seed(5)
    ones = policy.compute_loss({**batch, "loss_mask": torch.ones(3, 8, dtype=torch.bool)})
    torch.testing.assert_close(ones, loss)
    torch.manual_seed(5)
    half = torch.zeros(3, 8, 16)
    half[:, :4] = 1.0
    assert not torch.isclose(policy.compute_loss({**batch, "loss_mask": half}), loss)
    with pytest.raises(ValueError, match=r"loss_mask'\]: expected shape \(3, 8\)"):
        policy.compute_loss({**batch, "loss_mask": torch.ones(3, 7)})


@pytest.mark.slow
def test_policy_overfits_a_few_fixed_windows(overfit):
    # Low-dim observations and sample prediction keep this within a few CPU seconds; the
    # image path and the other prediction types are covered by the tests above.
    meta = {
        "obs": {
            "robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"},
        },
        "action": {"shape": [16]},
    }
    policy = tiny_policy(meta, scheduler("ddpm", "sample"), seed=0)
    g = seeded(1)
    state = torch.rand(4, 3, 16, generator=g) * 2 - 1
    torque = torch.randn(4, 3, 14, generator=g) * 5
    phase = torch.linspace(0, 1, 8)[None, :, None] * 3 + torch.arange(16)[None, None, :] * 0.3
    action = state[:, -1:, :] + 0.5 * torch.sin(phase)  # distinct per window
    normalizer = LinearNormalizer()
    normalizer.fit({"robot_state": state, "joint_torque": torque, "action": action})
    policy.set_normalizer(normalizer)

    repeated = {
        "obs": {"robot_state": state.repeat(8, 1, 1), "joint_torque": torque.repeat(8, 1, 1)},
        "action": action.repeat(8, 1, 1),
    }
    losses = overfit(policy, repeated, 150)
    start, end = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert end < start / 10, (start, end)

    policy.eval()
    spread = (action - action.mean(0)).abs().mean()
    obs = {"robot_state": state, "joint_torque": torque}
    for kind, steps in (("ddpm", 100), ("ddim", 10)):
        policy.noise_scheduler = scheduler(kind, "sample")
        pred = policy.predict_action(obs, generator=seeded(0), num_inference_steps=steps)
        error = (pred["action_pred"] - action).abs().mean()
        assert error < 0.1 * spread, (kind, error.item(), spread.item())
