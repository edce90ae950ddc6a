import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ttf_vla.envs.preprocess import center_crop_resize
from ttf_vla.models.openvla.processor import ImageProcessor
from ttf_vla.training.objective import action_logits, batch_sequences, crops, soft_token_loss

LOW, HIGH = 31745, 31999


def _pixels(seed: int, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return ImageProcessor().normalize(torch.rand(batch, 3, 224, 224, generator=g))


def test_teacher_forced_logits_are_the_inference_logits(tiny_checkpoint):
    """Training reads exactly the rows greedy decoding reads: the first row equals step()'s logits, and
    feeding the generated tokens back reproduces every later choice."""
    model, tok = tiny_checkpoint.model, tiny_checkpoint.tokenizer
    prompt = tok.prompt_ids("pick up the alphabet soup and place it in the basket")
    pixels = _pixels(0)
    out = model.step(pixels, torch.tensor([prompt]))
    rows, lengths = batch_sequences([prompt], out.token_ids, model.config.pad_token_id)
    with torch.no_grad():
        logits = action_logits(model, pixels, rows, lengths)
    torch.testing.assert_close(logits[:, 0], out.first_logits, atol=1e-4, rtol=1e-4)
    assert torch.equal(logits.argmax(-1), out.token_ids)


def test_right_padding_does_not_change_a_sample(tiny_checkpoint):
    model, tok = tiny_checkpoint.model, tiny_checkpoint.tokenizer
    short = tok.prompt_ids("pick up the butter and place it in the basket")
    long = tok.prompt_ids("pick up the chocolate pudding and place it in the basket")
    assert len(short) != len(long)
    targets = torch.randint(LOW, HIGH + 1, (2, 7), generator=torch.Generator().manual_seed(1))
    pixels = _pixels(2, batch=2)
    with torch.no_grad():
        together = action_logits(model, pixels, *batch_sequences([short, long], targets, 32000))
        alone = action_logits(model, pixels[:1], *batch_sequences([short], targets[:1], 32000))
    torch.testing.assert_close(together[:1], alone, atol=1e-4, rtol=1e-4)


def test_batch_sequences_checks_shapes():
    with pytest.raises(ValueError, match=r"\[B, 7\]"):
        batch_sequences([[1, 2]], torch.zeros(1, 6, dtype=torch.long), 32000)


def test_soft_loss_without_spread_is_cross_entropy():
    logits = torch.randn(3, 7, 32064, generator=torch.Generator().manual_seed(0))
    targets = torch.randint(LOW, HIGH + 1, (3, 7), generator=torch.Generator().manual_seed(1))
    expected = F.cross_entropy(logits.reshape(-1, 32064), targets.reshape(-1))
    torch.testing.assert_close(soft_token_loss(logits, targets, 0.0, LOW, HIGH), expected)


def test_soft_loss_prefers_near_bins_and_stays_in_the_action_range():
    targets = torch.tensor([[HIGH] * 7])  # the edge bin: neighbours beyond it are not action tokens
    def loss_with_peak(token: int) -> float:
        logits = torch.zeros(1, 7, 32064)
        logits[..., token] = 10.0
        return float(soft_token_loss(logits, targets, 1.5, LOW, HIGH))
    assert loss_with_peak(HIGH) < loss_with_peak(HIGH - 2) < loss_with_peak(HIGH - 6)
    assert loss_with_peak(HIGH - 6) < loss_with_peak(100)  # a non-action token is worst


def test_centre_crop_matches_the_evaluation_crop():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (28, 28, 3), dtype=np.uint8)
    image = np.asarray(np.kron(base, np.ones((8, 8, 1))), dtype=np.uint8)  # smooth enough for two bilinear kernels
    expected = center_crop_resize(image).astype(np.float32) / 255
    rgb = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    ours = crops(rgb, 0.9, centre=True)[0].permute(1, 2, 0).numpy()
    assert np.median(np.abs(ours - expected)) < 1 / 255


def test_random_crops_move_within_the_image_and_follow_the_generator():
    rgb = torch.rand(4, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    a = crops(rgb, 0.9, torch.Generator().manual_seed(5))
    b = crops(rgb, 0.9, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.shape == rgb.shape
    assert not torch.allclose(a, crops(rgb, 0.9, centre=True))
    with pytest.raises(ValueError, match="crop_scale"):
        crops(rgb, 1.5)
