"""Shared fixtures."""

import pytest
import torch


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
