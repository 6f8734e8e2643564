"""One intra-op thread for the planner tests: their tensors are small, and on a loaded machine
torch's thread pool stalls for milliseconds per op (the setting is restored afterwards)."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
