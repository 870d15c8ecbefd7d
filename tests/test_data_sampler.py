"""SequenceSampler windows, edge padding, key_first_k, episode masks and splits."""

import numpy as np
import pytest

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.sampler import SequenceSampler, downsample_mask, get_val_mask


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    """Three episodes whose step value encodes (episode, step): 100 * e + t."""
    rb = ReplayBuffer.create(tmp_path_factory.mktemp("s") / "s.zarr")
    for e, length in enumerate((6, 4, 9)):
        t = np.arange(length)
        value = (100 * e + t).astype(np.float32)
        rb.add_episode(
            {
                "obs": np.stack([value, -value], 1),
                "camera_0": np.broadcast_to(
                    (value % 256).astype(np.uint8)[:, None, None, None], (length, 8, 8, 3)
                ).copy(),
            },
            compressors={"camera_0": None},
        )
    return rb


def test_windows_and_padding_at_both_ends(buffer):
    sampler = SequenceSampler(buffer, sequence_length=5, pad_before=2, pad_after=3)
    # Per episode: starts from -2 to L - 5 + 3 -> L + 1 windows.
    assert len(sampler) == (6 + 1) + (4 + 1) + (9 + 1)
    first = sampler.sample_sequence(0)["obs"][:, 0]
    np.testing.assert_array_equal(first, [0, 0, 0, 1, 2])  # first frame repeated
    last_of_ep0 = sampler.sample_sequence(6)["obs"][:, 0]
    np.testing.assert_array_equal(last_of_ep0, [4, 5, 5, 5, 5])  # last frame repeated
    # Short episode 1 (4 steps): padded on both sides within one window.
    ep1 = sampler.sample_sequence(7)["obs"][:, 0]
    np.testing.assert_array_equal(ep1, [100, 100, 100, 101, 102])
    every = np.concatenate([sampler.sample_sequence(i)["obs"][:, 0] for i in range(len(sampler))])
    # No window crosses an episode boundary.
    for i in range(len(sampler)):
        w = sampler.sample_sequence(i)["obs"][:, 0]
        assert len(set((w // 100).astype(int))) == 1
    assert set(every.astype(int)) == set(range(6)) | set(range(100, 104)) | set(range(200, 209))


def test_no_padding_gives_only_full_windows(buffer):
    sampler = SequenceSampler(buffer, sequence_length=5)
    assert len(sampler) == 2 + 0 + 5  # episode 1 is too short
    window = sampler.sample_sequence(2)["obs"][:, 0]
    np.testing.assert_array_equal(window, [200, 201, 202, 203, 204])


def test_key_first_k_loads_leading_frames_only(buffer):
    sampler = SequenceSampler(
        buffer, sequence_length=6, pad_before=2, pad_after=1, key_first_k={"camera_0": 3}
    )
    sample = sampler.sample_sequence(1)
    assert sample["obs"].shape == (6, 2) and sample["camera_0"].shape == (3, 8, 8, 3)
    np.testing.assert_array_equal(sample["camera_0"][:, 0, 0, 0], sample["obs"][:3, 0])


def test_episode_mask_selects_episodes(buffer):
    sampler = SequenceSampler(
        buffer, sequence_length=3, pad_before=1, episode_mask=np.array([False, True, False])
    )
    values = {int(sampler.sample_sequence(i)["obs"][0, 0]) // 100 for i in range(len(sampler))}
    assert values == {1}
    with pytest.raises(ValueError, match=r"expected \(3,\)"):
        SequenceSampler(buffer, sequence_length=3, episode_mask=np.ones(2, bool))
    with pytest.raises(KeyError, match="action"):
        SequenceSampler(buffer, sequence_length=3, keys=["action"])


def test_val_mask_and_downsample():
    val = get_val_mask(20, 0.25, seed=3)
    assert val.sum() == 5
    np.testing.assert_array_equal(val, get_val_mask(20, 0.25, seed=3))  # seeded
    assert not np.array_equal(val, get_val_mask(20, 0.25, seed=4))
    assert get_val_mask(1, 0.5, seed=0).sum() == 0  # the only episode trains
    assert get_val_mask(3, 0.9, seed=0).sum() == 2  # one stays for training
    train = downsample_mask(~val, 6, seed=0)
    assert train.sum() == 6 and not (train & val).any()
    np.testing.assert_array_equal(downsample_mask(~val, None), ~val)


@pytest.mark.parametrize("cache_low_dim", [True, False])
def test_batched_windows_equal_the_windows_one_by_one(buffer, cache_low_dim):
    # The images stay in zarr (read window by window); "obs" is gathered from RAM when cached.
    sampler = SequenceSampler(
        buffer, sequence_length=5, pad_before=2, pad_after=3, key_first_k={"camera_0": 3},
        cache_low_dim=cache_low_dim,
    )
    idx = [0, len(sampler) - 1, 6, 7, 3, 3]  # both padded ends, an episode boundary, a repeat
    batch = sampler.sample_sequences(idx)
    for key in ("obs", "camera_0"):
        expected = np.stack([sampler.sample_sequence(i)[key] for i in idx])
        assert batch[key].dtype == expected.dtype
        np.testing.assert_array_equal(batch[key], expected)
    assert batch["camera_0"].shape == (6, 3, 8, 8, 3)
