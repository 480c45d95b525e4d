import pytest
import torch


@pytest.fixture(autouse=True)
def single_thread():
    """These tests solve many tiny batched problems: one intra-op thread is much faster on a
    shared 2-core machine (thread hand-off dominates); restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
