import pytest
import torch

from ttf_vla.models.oft import random_oft_checkpoint


@pytest.fixture(scope="module")
def oft():
    """The tiny random OFT model in fp32 (32 decoder layers, two tiny towers), with its tokenizer."""
    return random_oft_checkpoint("tiny", seed=0)


@pytest.fixture
def inputs(oft):
    """Two cameras' pixel values, a prompt and normalised proprio, batch of one, fixed seed."""
    g = torch.Generator().manual_seed(3)
    pixel_values = torch.randn(1, 12, 224, 224, generator=g)
    ids = torch.tensor([oft.tokenizer.prompt_ids("put the bowl on the plate")])
    proprio = torch.rand(1, 8, generator=g) * 2 - 1
    return pixel_values, ids, proprio
