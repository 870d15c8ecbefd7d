"""The names diffusion_policy code uses for the replay buffer and the UNet behave like
diffpour's own."""

import numpy as np
import pytest
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.model.diffusion.conditional_unet1d import ConditionalUnet1D


def episode(length: int, offset: float) -> dict[str, np.ndarray]:
    return {
        "action": np.full((length, 2), offset, dtype=np.float32),
        "timestamp": np.arange(length, dtype=np.float64) + offset,
    }


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path)
    for k, length in enumerate((3, 5, 2)):
        rb.add_episode(episode(length, float(k)))
    return path


def test_create_from_path_opens_like_open(store, tmp_path):
    ours = ReplayBuffer.open(store)
    theirs = ReplayBuffer.create_from_path(store)
    assert theirs.read_only and theirs.keys() == ours.keys()
    np.testing.assert_array_equal(theirs.episode_ends, ours.episode_ends)
    np.testing.assert_array_equal(theirs["action"][:], ours["action"][:])
    appended = ReplayBuffer.create_from_path(store, mode="a")
    appended.add_episode(episode(4, 9.0))
    assert ReplayBuffer.open(store).n_episodes == 4
    with pytest.raises(FileNotFoundError):
        ReplayBuffer.create_from_path(tmp_path / "missing.zarr")
    with pytest.raises(ValueError, match="mode"):
        ReplayBuffer.create_from_path(store, mode="w")


def test_create_from_path_in_append_mode_makes_a_missing_store(tmp_path):
    for path in (tmp_path / "new.zarr", tmp_path / "empty_dir"):
        if path.name == "empty_dir":
            path.mkdir()
        rb = ReplayBuffer.create_from_path(path, mode="a")
        assert rb.n_episodes == 0 and not rb.read_only
        rb.add_episode(episode(3, 1.0))
        assert ReplayBuffer.open(path).n_episodes == 1


def test_get_episode_slice_is_episode_slice(store):
    rb = ReplayBuffer.open(store)
    for i in (0, 1, 2, -1, -3):
        assert rb.get_episode_slice(i) == rb.episode_slice(i)
    assert rb.get_episode_slice(1) == slice(3, 8)
    with pytest.raises(IndexError):
        rb.get_episode_slice(3)


def small_unet(**kwargs) -> ConditionalUnet1D:
    return ConditionalUnet1D(5, 6, diffusion_step_embed_dim=8, down_dims=(16, 32),
                             kernel_size=3, n_groups=4, **kwargs)


def test_unet_takes_local_cond_none_and_refuses_a_local_condition():
    torch.manual_seed(0)
    unet = small_unet().eval()
    torch.manual_seed(0)
    same = small_unet(local_cond_dim=None).eval()
    for a, b in zip(unet.state_dict().values(), same.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    sample, cond = torch.randn(2, 4, 5), torch.randn(2, 6)
    with torch.no_grad():
        ours = unet(sample, 7, global_cond=cond)
        # as diffusion_policy's policies call it
        torch.testing.assert_close(unet(sample, 7, local_cond=None, global_cond=cond), ours)
        with pytest.raises(ValueError, match="local_cond must be None"):
            unet(sample, 7, local_cond=torch.zeros(2, 4, 3), global_cond=cond)
    with pytest.raises(ValueError, match="local_cond_dim must be None"):
        small_unet(local_cond_dim=3)
