"""Shared fixtures. (Helpers that need no fixture are in helpers.py.)"""

import pytest
import torch

from diffpour.dataset.synthetic import write_synthetic_pouring_dataset


@pytest.fixture
def one_torch_thread():
    """Small models on a shared 2-core machine run faster without thread oversubscription."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def overfit():
    """``overfit(policy, batch, steps)``: AdamW steps on one fixed batch; the losses."""

    def run(policy, batch, steps: int, lr: float = 1e-3) -> list[float]:
        optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=1e-6)
        losses = []
        for _ in range(steps):
            loss = policy.compute_loss(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        return losses

    return run


@pytest.fixture(scope="session")
def synthetic_store(tmp_path_factory):
    """``synthetic_store(seed, **kwargs)``: a new synthetic kuka_pouring store, by default of
    4 episodes of 24 steps at the simulator's camera size (48x64); its path."""

    def write(seed: int, n_episodes: int = 4, episode_length: int = 24,
              image_shape=(48, 64), **kwargs):
        path = tmp_path_factory.mktemp("data") / "pouring.zarr"
        return write_synthetic_pouring_dataset(path, n_episodes=n_episodes,
                                               episode_length=episode_length,
                                               image_shape=image_shape, seed=seed, **kwargs)

    return write
