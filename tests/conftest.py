import pytest
import torch


@pytest.fixture(autouse=True)
def _deterministic_torch():
    # One thread: deterministic and not at the mercy of a busy second core.
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
