import pytest
import torch

from ttf_vla.models.openvla import load_checkpoint
from ttf_vla.models.openvla.processor import ImageProcessor
from ttf_vla.models.openvla.tiny import SIZES, _tower, build_model, small_config
from ttf_vla.models.openvla.tiny_tokenizer import tiny_prompt_tokenizer
from ttf_vla.training import TrainConfig, Trainer, train
from ttf_vla.training.objective import action_logits, batch_sequences
from ttf_vla.training.trainer import CHECKPOINT_DIR
from ttf_vla.training.widen import widen_state_dict, widen_tensor

# "tiny" with towers twice as wide: twice the heads, SigLIP's MLP exactly twice tiny's 179 units.
TINY_WIDE = dict(SIZES["tiny"], towers=(_tower(64, 2, 4), dict(_tower(96, 2, 4), mlp_ratio=358.5 / 96)))


@pytest.fixture
def tiny_wide(monkeypatch):
    monkeypatch.setitem(SIZES, "tiny-wide", TINY_WIDE)
    return "tiny-wide"


def _logits(model, seed=0):
    torch.manual_seed(seed)
    pixels = ImageProcessor().normalize(torch.rand(2, 3, 224, 224))
    targets = torch.randint(31744, 32000, (2, 7))
    rows, lengths = batch_sequences([tiny_prompt_tokenizer().prompt_ids("pick up the bbq sauce")] * 2, targets,
                                    model.config.pad_token_id)
    with torch.no_grad():
        return action_logits(model.eval(), pixels, rows, lengths)


def test_widened_model_computes_what_the_narrow_one_did(tiny_wide):
    narrow = build_model(small_config("tiny"), seed=1)
    wide = build_model(small_config(tiny_wide), seed=2)
    before = _logits(wide)
    wide.load_state_dict(widen_state_dict(narrow.state_dict(), wide.state_dict()))
    expected, got = _logits(narrow), _logits(wide)
    assert not torch.allclose(before, expected, atol=1e-3)  # the comparison can fail
    assert torch.allclose(got, expected, atol=1e-4)


def test_noise_parts_the_twins_but_keeps_the_function_close(tiny_wide):
    narrow = build_model(small_config("tiny"), seed=1)
    wide = build_model(small_config(tiny_wide), seed=2)
    wide.load_state_dict(widen_state_dict(narrow.state_dict(), wide.state_dict(), 0.01, torch.Generator().manual_seed(0)))
    qkv = wide.state_dict()["vision_backbone.featurizer.blocks.0.attn.qkv.weight"]
    q = qkv[:64]
    assert not torch.equal(q[:32], q[32:])  # head 0 and its twin (head 2) differ
    assert torch.allclose(q[:32, :32] * 2, narrow.state_dict()["vision_backbone.featurizer.blocks.0.attn.qkv.weight"][:32])
    expected, got = _logits(narrow), _logits(wide)
    assert (got - expected).abs().max() < 0.05 * expected.abs().max()


def test_widen_tensor_duplicates_outputs_and_halves_inputs():
    weight = torch.arange(6.0).reshape(3, 2)  # q, k and v rows of a layer 2 wide with 1 unit each
    wide = widen_tensor("blocks.0.attn.qkv.weight", weight, torch.Size([6, 4]))
    assert wide[:, :2].mul(2).tolist() == [[0, 1], [0, 1], [2, 3], [2, 3], [4, 5], [4, 5]]
    assert torch.equal(wide[:, :2], wide[:, 2:])
    projector = widen_tensor("projector.fc1.weight", torch.tensor([[1.0, 2.0, 3.0]]), torch.Size([1, 6]), input_parts=(1, 2))
    assert projector.tolist() == [[0.5, 0.5, 1.0, 1.5, 1.0, 1.5]]  # each tower's features are duplicated in place


def test_widening_refuses_what_is_not_a_doubling():
    with pytest.raises(ValueError, match="axis 0 goes from 3 to 5"):
        widen_tensor("norm.weight", torch.ones(3), torch.Size([5]))
    with pytest.raises(ValueError, match="more than width"):
        widen_state_dict({"a": torch.ones(1)}, {"b": torch.ones(1)})


def test_trainer_starts_a_wider_model_from_a_narrow_checkpoint(fake_demos, tmp_path, tiny_wide):
    base = dict(steps=1, batch_size=2, save_every=1, log_every=1, warmup=1, val_every_nth_episode=0, threads=1)
    train(fake_demos, tmp_path / "narrow", TrainConfig(size="tiny", **base))
    narrow = load_checkpoint(tmp_path / "narrow" / CHECKPOINT_DIR, dtype=torch.float32).model
    trainer = Trainer(fake_demos, tmp_path / "wide", TrainConfig(size=tiny_wide, init=str(tmp_path / "narrow" / CHECKPOINT_DIR), **base))
    assert (_logits(trainer.model) - _logits(narrow)).abs().max() < 0.05 * _logits(narrow).abs().max()
    wide_checkpoint = trainer.write_checkpoint()
    with pytest.raises(ValueError, match="neither a 'tiny' checkpoint nor a narrower one.*only doubles"):
        Trainer(fake_demos, tmp_path / "back", TrainConfig(size="tiny", init=str(wide_checkpoint), **base))
