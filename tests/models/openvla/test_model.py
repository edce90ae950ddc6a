import numpy as np
import pytest
import torch

from ttf_vla.quickstart import DEMO_INSTRUCTION as INSTRUCTION
from ttf_vla.quickstart import DEMO_UNNORM_KEY as KEY
from ttf_vla.fusion import preset
from ttf_vla.models.openvla import OpenVLA, OpenVLAConfig
from ttf_vla.models.openvla.vision import tower_features
from ttf_vla.policies import OpenVLAPolicy


def run(policy, frames):
    records = []
    for frame in frames:
        policy.act(frame, INSTRUCTION, KEY)
        records.append(policy.last)
    return records


def test_keyframes_and_ttf_off_match_the_baseline_to_the_bit(tiny_checkpoint, moving_frames):
    baseline = run(OpenVLAPolicy(tiny_checkpoint), moving_frames)
    fused_policy = OpenVLAPolicy(tiny_checkpoint, setting="libero")
    fused = run(fused_policy, moving_frames)
    keyframes = [i for i, r in enumerate(fused) if r.is_keyframe]
    assert keyframes == [0, 3, 6]
    for i in keyframes:
        assert fused[i].token_ids == baseline[i].token_ids
        assert torch.equal(fused[i].first_logits, baseline[i].first_logits)
        np.testing.assert_array_equal(fused[i].action, baseline[i].action)
    # Non-keyframes really reuse tokens (and so see different features).
    assert all(sum(r.reused.values()) > 0 for i, r in enumerate(fused) if i not in keyframes)
    assert any(not torch.equal(fused[i].first_logits, baseline[i].first_logits) for i in (1, 2, 4, 5))

    # Switched off per call: the same weights give the baseline, and TTF's episode state is untouched.
    fused_policy.reset()
    with fused_policy.ttf_disabled():
        off = run(fused_policy, moving_frames)
    assert all(torch.equal(a.first_logits, b.first_logits) for a, b in zip(off, baseline))
    assert fused_policy.fusion.step == 0
    assert all(r.reused == {"dino": 0, "siglip": 0} and not r.is_keyframe for r in off)


def test_static_sequence_attention_only_rate_through_the_model(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting=preset("attention-only"))
    run(policy, [moving_frames[0]] * 6)
    assert policy.stats.fusion_rate == pytest.approx(2 / 3 * 186 / 256, abs=0)


def test_static_scene_pixel_only_reuses_everything_between_keyframes(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting=preset("pixel-only"))
    records = run(policy, [moving_frames[0]] * 3)
    assert [r.reused for r in records] == [{"dino": 0, "siglip": 0}] + [{"dino": 256, "siglip": 256}] * 2


def test_black_and_white_images_give_different_action_logits(tiny_checkpoint):
    policy = OpenVLAPolicy(tiny_checkpoint)
    logits = []
    for value in (0, 255):
        policy.act(np.full((224, 224, 3), value, np.uint8), INSTRUCTION, KEY)
        logits.append(policy.last.first_logits)
    assert (logits[0] - logits[1]).abs().max() > 1e-3


def test_reset_makes_the_next_step_a_keyframe(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="libero")
    first = run(policy, moving_frames[:2])
    policy.reset()
    again = run(policy, moving_frames[:2])
    assert again[0].is_keyframe and again[0].step == 0 and policy.stats.queries == 2
    assert [r.token_ids for r in again] == [r.token_ids for r in first]


def test_paper_literal_reports_one_mask_under_both_towers(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="paper-literal")
    records = run(policy, moving_frames[:2])
    assert records[1].recompute["dino"] == records[1].recompute["siglip"]
    assert 70 <= len(records[1].recompute["dino"]) < 256


def test_action_attention_mode_reads_a_real_row(tiny_checkpoint, moving_frames):
    text = OpenVLAPolicy(tiny_checkpoint, setting="attention-only")
    action = OpenVLAPolicy(tiny_checkpoint, setting="attention-only:attention=action")
    run(text, moving_frames[:2])
    run(action, moving_frames[:2])
    # The reference's broken action mode always picks patches 0..69; ours follows the attention of the
    # last prefill row, not the text rows' mean.
    assert action.last.recompute["dino"] != list(range(70))
    assert action.last.recompute["dino"] != text.last.recompute["dino"]
    assert len(action.last.recompute["dino"]) == 70


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((224, 224, 3), np.float32), "uint8"),
        (np.zeros((224, 224), np.uint8), "HxWx3"),
        ("frame.png", "PIL.Image or an HxWx3 uint8"),
    ],
)
def test_bad_images_are_rejected(tiny_checkpoint, image, message):
    with pytest.raises((ValueError, TypeError), match=message):
        OpenVLAPolicy(tiny_checkpoint).act(image, INSTRUCTION, KEY)


def test_bad_unnorm_key_and_instruction_are_rejected(tiny_checkpoint):
    policy = OpenVLAPolicy(tiny_checkpoint)
    image = np.zeros((224, 224, 3), np.uint8)
    with pytest.raises(ValueError, match="unknown unnorm_key 'bridge_orig'; this checkpoint has: libero_10_no_noops, libero_goal_no_noops, libero_object_no_noops"):
        policy.act(image, INSTRUCTION, "bridge_orig")
    with pytest.raises(ValueError, match="pass unnorm_key, one of: libero_10_no_noops, "):
        policy.act(image, INSTRUCTION, None)
    with pytest.raises(ValueError, match="instruction|task"):
        policy.act(image, "  ", KEY)
    assert policy.step == 0  # rejected requests leave no trace


def test_preset_layer_beyond_the_decoder_fails_at_construction(tiny_checkpoint):
    with pytest.raises(ValueError, match="attention_layer=40 but this decoder has 32 layers"):
        OpenVLAPolicy(tiny_checkpoint, setting="libero:layer=40")


def test_tower_features_are_the_second_to_last_block_without_prefix_or_norm(tiny_checkpoint):
    tower = tiny_checkpoint.model.vision_backbone.featurizer
    images = torch.randn(1, 3, 224, 224)
    x = tower.norm_pre(tower._pos_embed(tower.patch_embed(images)))
    for block in tower.blocks[:-1]:
        x = block(x)
    assert tower.num_prefix_tokens == 5  # CLS + 4 registers
    torch.testing.assert_close(tower_features(tower, images), x[:, 5:], rtol=0, atol=0)
    # ... and exactly what OpenVLA's remote code computes.
    (reference,) = tower.get_intermediate_layers(images, n={len(tower.blocks) - 2})
    assert torch.equal(tower_features(tower, images), reference)


def test_full_size_architecture_matches_the_real_checkpoint():
    with torch.device("meta"):
        model = OpenVLA(OpenVLAConfig())
    from ttf_vla.models.openvla.checkpoint import to_checkpoint_key

    state = {to_checkpoint_key(k): v for k, v in model.state_dict().items()}

    def count(prefix):
        return sum(v.numel() for k, v in state.items() if k.startswith(prefix))

    assert len(state) == 982
    assert count("") == 7_541_237_184
    assert count("vision_backbone.featurizer.") == 303_230_976
    assert count("vision_backbone.fused_featurizer.") == 427_680_704
    assert count("projector.") == 71_385_600
    assert count("language_model.") == 6_738_939_904
    for key in (
        "vision_backbone.featurizer.blocks.23.ls2.scale_factor",
        "vision_backbone.fused_featurizer.attn_pool.latent",
        "language_model.model.layers.31.self_attn.q_proj.weight",
        "language_model.model.embed_tokens.weight",
        "language_model.lm_head.weight",
        "projector.fc3.bias",
    ):
        assert key in state
    assert state["language_model.model.embed_tokens.weight"].shape == (32064, 4096)


def test_a_failed_query_restarts_the_episode_state(tiny_checkpoint, moving_frames, monkeypatch):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="libero")
    run(policy, moving_frames[:2])
    lm = tiny_checkpoint.model.language_model

    def broken(*args, **kwargs):
        raise RuntimeError("CUDA out of memory (simulated)")

    monkeypatch.setattr(lm, "forward", broken)
    with pytest.raises(RuntimeError, match="simulated"):
        policy.act(moving_frames[2], INSTRUCTION, KEY)
    monkeypatch.undo()
    policy.act(moving_frames[3], INSTRUCTION, KEY)  # no "missing attention" error: a fresh keyframe
    assert policy.last.is_keyframe and policy.fusion.step == 1
