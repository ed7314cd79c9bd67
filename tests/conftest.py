"""Fixtures shared by the test modules."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """The cpu presets' setting, under which the critic gets a thread (or a process) of its own;
    the thread count is restored afterwards, whatever the test set it to."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
