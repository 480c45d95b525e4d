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


@pytest.fixture
def failing_compiler(tmp_path):
    """``make(name)``: a compiler script that prints ``<name>: no such thing`` and fails."""
    def make(name):
        path = tmp_path / f"broken-{name}"
        path.write_text(f"#!/bin/sh\necho '{name}: no such thing' >&2\nexit 1\n")
        path.chmod(0o755)
        return path
    return make
