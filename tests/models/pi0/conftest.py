import pytest
import torch

from ttf_vla.models.pi0 import make_pi0_checkpoint, random_pi0_checkpoint

PRIMARY, WRIST, EMPTY = "observation.images.image", "observation.images.image2", "observation.images.empty_camera_0"
TEXT = "pick up the alphabet soup and place it in the basket"


@pytest.fixture(scope="session")
def pi0_dir(tmp_path_factory):
    return make_pi0_checkpoint(tmp_path_factory.mktemp("pi0") / "checkpoint", seed=0)


@pytest.fixture(scope="session")
def pi0():
    return random_pi0_checkpoint("tiny", seed=0)


def query(pi0, seed=0, batch=1, cameras=(PRIMARY, WRIST)):
    """Images in [-1, 1] for `cameras`, the prompt, a normalised padded state and the noise, from a seed."""
    g = torch.Generator().manual_seed(seed)
    c = pi0.model.config
    images = {k: torch.rand(batch, 3, 224, 224, generator=g) * 2 - 1 for k in cameras}
    tokens, mask = pi0.tokenizer.encode([TEXT] * batch)
    state = torch.zeros(batch, c.max_state_dim)
    state[:, : c.state_dim] = torch.randn(batch, c.state_dim, generator=g)
    noise = torch.randn(batch, c.chunk_size, c.max_action_dim, generator=g)
    return images, tokens, mask, state, noise
