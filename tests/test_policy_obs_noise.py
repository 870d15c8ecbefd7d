"""policy.obs_noise: training-time noise on the named low-dim inputs, nowhere else."""

import pytest
import torch
from helpers import seeded, tiny_policy, tiny_scheduler

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer

META = {
    "obs": {
        "robot_state": {"shape": [16], "type": "low_dim"},
        "object_state": {"shape": [14], "type": "low_dim"},
    },
    "action": {"shape": [16]},
}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy(obs_noise=None):
    policy = tiny_policy(META, tiny_scheduler("ddpm", "sample"), seed=0, obs_noise=obs_noise)
    normalizer = LinearNormalizer()
    for key in ("robot_state", "object_state", "action"):
        normalizer[key] = SingleFieldLinearNormalizer.create_identity()
    policy.set_normalizer(normalizer)
    return policy


def _batch():
    g = seeded(1)
    return {"obs": {"robot_state": torch.randn(4, 3, 16, generator=g),
                    "object_state": torch.randn(4, 3, 14, generator=g)},
            "action": torch.randn(4, 8, 16, generator=g)}


def _encoder_inputs(policy, batch, seed=0):
    """What the encoder received in one compute_loss call."""
    seen = {}
    original = policy.encode_obs

    def spy(nobs):
        seen.update({k: v.clone() for k, v in nobs.items()})
        return original(nobs)

    policy.encode_obs = spy
    torch.manual_seed(seed)
    policy.compute_loss(batch)
    return seen


def test_noise_reaches_only_the_named_key_at_the_configured_scale():
    batch = _batch()
    clean = _encoder_inputs(_policy(), batch)
    noisy = _encoder_inputs(_policy({"robot_state": 0.5}), batch)
    assert torch.equal(clean["object_state"], noisy["object_state"])
    assert torch.equal(clean["robot_state"], batch["obs"]["robot_state"])  # identity normalizer
    delta = noisy["robot_state"] - clean["robot_state"]
    assert 0.35 < delta.std().item() < 0.65  # 192 draws of std 0.5
    # every step of the history gets its own draw
    assert not torch.allclose(delta[:, 0], delta[:, 1])


def test_no_noise_leaves_the_loss_unchanged_and_inference_is_never_noised():
    batch = _batch()
    losses = []
    for noise in (None, {}, {"robot_state": 0.0}):
        torch.manual_seed(3)
        losses.append(_policy(noise).compute_loss(batch).item())
    assert losses[0] == losses[1] == losses[2]
    obs = {k: v for k, v in batch["obs"].items()}
    out = []
    for noise in (None, {"robot_state": 5.0}):
        policy = _policy(noise).eval()
        out.append(policy.predict_action(obs, generator=seeded(0), num_inference_steps=3))
    assert torch.equal(out[0]["action"], out[1]["action"])


def test_bad_settings_name_the_key():
    with pytest.raises(ValueError, match=r"'joint_torque' is not a low-dim observation"):
        _policy({"joint_torque": 0.1})
    with pytest.raises(ValueError, match=r"obs_noise\['robot_state'\] must be >= 0"):
        _policy({"robot_state": -0.1})
