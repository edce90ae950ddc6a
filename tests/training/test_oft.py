"""Behaviour cloning of OpenVLA-OFT: chunk targets, both cameras and the proprio, L1, resume, the checkpoint."""

import json

import numpy as np
import pytest
import torch

from ttf_vla.models.oft import is_oft_checkpoint, load_oft_checkpoint
from ttf_vla.policies import OFTPolicy
from ttf_vla.training import OFTTrainer, TrainConfig, load_oft_demos
from ttf_vla.models.oft.tiny import build_oft_model, oft_config
from ttf_vla.models.openvla.tiny_tokenizer import tiny_prompt_tokenizer
from ttf_vla.training.oft import chunk_targets, predicted_chunks
from ttf_vla.training.trainer import CHECKPOINT_DIR, LOG_FILE

CONFIG = TrainConfig(arch="oft", size="tiny", steps=4, batch_size=4, save_every=2, log_every=1, warmup=2,
                     val_every_nth_episode=3, threads=1)


def test_chunk_targets_repeat_the_last_action_past_the_end():
    actions = np.arange(5, dtype=np.float64)[:, None] * np.ones((1, 2))
    chunks = chunk_targets(actions, 3)
    assert chunks.shape == (5, 3, 2)
    assert chunks[:, :, 0].tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]]


def test_the_training_forward_is_the_inference_forward_for_prompts_of_several_lengths():
    torch.manual_seed(0)
    model = build_oft_model(oft_config(), seed=0).eval()
    tokens = tiny_prompt_tokenizer()
    texts = ["pick up the milk", "pick up the orange juice and place it in the basket", "pick up the milk", "go"]
    prompts = [tokens.prompt_ids(t) for t in texts]
    assert len({len(p) for p in prompts}) == 3
    pixel_values, proprio = torch.randn(4, 12, 224, 224), torch.randn(4, 8)
    with torch.no_grad():
        batched = predicted_chunks(model, pixel_values, prompts, proprio)
        alone = [model.predict(pixel_values[i : i + 1], torch.tensor([prompts[i]]), proprio[i : i + 1]) for i in range(4)]
    assert batched.shape == (4, 8, 7)
    torch.testing.assert_close(batched, torch.cat(alone), rtol=1e-4, atol=1e-5)


def test_demos_carry_both_cameras_proprio_and_chunks(fake_oft_demos, fake_demos):
    data = load_oft_demos(fake_oft_demos, "libero_object_no_noops", 8)
    assert data.frames.shape == data.wrist_frames.shape == (len(data), 224, 224, 3) and len(data) == 36
    assert data.chunks.shape == (36, 8, 7) and data.proprio.shape == (36, 8)
    assert float(data.proprio.abs().max()) <= 1.0  # normalised with its own q01 / q99, clipped
    stats = data.norm_stats["libero_object_no_noops"]
    assert set(stats["proprio"]) >= {"q01", "q99"} and set(stats["action"]["mask"]) == {True, False}
    assert set(data.chunks[..., 6].unique().tolist()) == {0.0, 1.0}  # the gripper raw, OpenVLA's convention
    # The frames filled row by row (the second pass) are the episodes' own, in order.
    from ttf_vla.demos.store import kept_episodes, read_episode

    episodes = [read_episode(p) for p in kept_episodes(fake_oft_demos)]
    assert torch.equal(data.wrist_frames, torch.from_numpy(np.concatenate([e.wrist_frames for e in episodes])))
    assert torch.equal(data.frames, torch.from_numpy(np.concatenate([e.frames for e in episodes])))
    with pytest.raises(ValueError, match="OpenVLA-OFT trains on the wrist camera and the proprio, which 6 episodes lack"):
        load_oft_demos(fake_demos, "libero_object_no_noops", 8)


def test_resuming_gives_the_same_model_and_the_checkpoint_acts(fake_oft_demos, tmp_path, resumed_equals_whole):
    lines = resumed_equals_whole(OFTTrainer, fake_oft_demos, tmp_path, CONFIG)
    assert [l["step"] for l in lines] == [1, 2, 3, 4] and "val_gripper_acc" in lines[1] and "gripper_acc" in lines[0]
    folder = tmp_path / "whole" / CHECKPOINT_DIR
    assert is_oft_checkpoint(folder) and (folder / "action_head--4_checkpoint.pt").is_file()  # named by its step
    checkpoint = load_oft_checkpoint(folder, dtype=torch.float32)
    frame = np.zeros((224, 224, 3), np.uint8)
    chunk = OFTPolicy(checkpoint, setting="libero").act_chunk(frame, frame, np.zeros(8), "pick up the butter and place it in the basket")
    assert chunk.shape == (8, 7) and np.all(np.isfinite(chunk))


def test_training_fits_a_small_set(fake_oft_demos, tmp_path):
    config = TrainConfig(arch="oft", size="tiny", steps=16, batch_size=6, lr=3e-3, warmup=2, save_every=16, log_every=4,
                         val_every_nth_episode=0, crop_scale=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, threads=1)
    OFTTrainer(fake_oft_demos, tmp_path / "fit", config).train()
    lines = [json.loads(l) for l in (tmp_path / "fit" / LOG_FILE).read_text().splitlines()]
    assert lines[-1]["loss"] < 0.7 * lines[0]["loss"]


def test_init_from_an_openvla_checkpoint_starts_the_vla(fake_oft_demos, fake_demos, tmp_path):
    from ttf_vla.models.openvla import load_checkpoint
    from ttf_vla.training.trainer import Trainer

    openvla = TrainConfig(size="tiny", steps=1, batch_size=2, save_every=1, log_every=1, warmup=1, val_every_nth_episode=0, threads=1)
    Trainer(fake_demos, tmp_path / "openvla", openvla).train()
    start = tmp_path / "openvla" / CHECKPOINT_DIR
    oft = OFTTrainer(fake_oft_demos, tmp_path / "oft", TrainConfig(**{**CONFIG.__dict__, "init": str(start)}))
    theirs = load_checkpoint(start, dtype=torch.float32).model.state_dict()
    assert all(torch.equal(oft.model.vla.state_dict()[k], theirs[k]) for k in theirs)
    with pytest.raises(ValueError, match="is not a 'libero-small' checkpoint"):
        OFTTrainer(fake_oft_demos, tmp_path / "other", TrainConfig(**{**CONFIG.__dict__, "size": "libero-small", "init": str(start)}))
