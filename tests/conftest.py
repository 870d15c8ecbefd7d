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
