"""Where TTF touches OFT: per-camera tokens and pixels, relevance from the prompt's own rows under
bidirectional attention, and a step that leaves a keyframe's chunk exactly the baseline's."""

from __future__ import annotations

import pytest
import torch

from ttf_vla.fusion import CameraFusion, preset
from ttf_vla.models.oft.adapter import OFTInputs

torch.set_num_threads(1)


def fusion(label="libero", **changes):
    return CameraFusion(preset(label).replace(**changes), ("primary", "wrist"))


@torch.no_grad()
def test_a_keyframe_is_the_baseline_bit_for_bit_and_still_cameras_are_fused(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    state = fusion()
    first = oft.model.step(pixel_values, ids, proprio, state)
    assert torch.equal(first.actions, oft.model.predict(pixel_values, ids, proprio))  # capture is a side computation
    assert all(step.is_keyframe for step in first.fusion.values())
    moved = pixel_values.clone()
    moved[:, 6:] += 0.3  # the wrist camera only
    second = oft.model.step(moved, ids, proprio, state)
    primary, wrist = second.fusion["primary"], second.fusion["wrist"]
    assert not primary.pixel_changed["dino"].any() and wrist.pixel_changed["dino"].all()
    assert int(primary.recompute["siglip"].sum()) == 70  # the attention top-k alone
    # Fused primary tokens equal fresh ones here (the same image), so the chunk is the baseline's up to float noise.
    torch.testing.assert_close(second.actions, oft.model.predict(moved, ids, proprio), atol=1e-5, rtol=0)


@torch.no_grad()
def test_reused_tokens_are_the_previous_ones(oft, inputs) -> None:
    """pixel-only with tau high enough that nothing changes: the second query sees the first query's tokens."""
    pixel_values, ids, proprio = inputs
    state = fusion("pixel-only", tau=1e9)
    oft.model.step(pixel_values, ids, proprio, state)
    other = torch.randn(pixel_values.shape, generator=torch.Generator().manual_seed(9))
    second = oft.model.step(other, ids, proprio, state)
    assert not any(step.recompute["dino"].any() for step in second.fusion.values())
    torch.testing.assert_close(second.actions, oft.model.predict(pixel_values, ids, proprio), atol=1e-5, rtol=0)


def test_fusion_pixels_are_each_cameras_own(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    adapter = oft.model.ttf

    def fusion_pixels(config, rgb):
        return adapter.fusion_pixels(config, OFTInputs(pixel_values, list(ids), proprio, rgb), 0)

    per_tower = fusion_pixels(preset("libero"), None)
    assert torch.equal(per_tower["wrist"]["siglip"], pixel_values[:, 9:12]) and torch.equal(per_tower["primary"]["dino"], pixel_values[:, :3])
    rgb = torch.rand(1, 6, 224, 224)
    shared = fusion_pixels(preset("paper-literal"), rgb)
    assert torch.equal(shared["wrist"], rgb[:, 3:])
    with pytest.raises(ValueError, match="pass rgb="):
        fusion_pixels(preset("paper-literal"), None)
    tokens = adapter.vision_tokens(OFTInputs(pixel_values, list(ids), proprio))
    assert set(tokens) == {"primary", "wrist"} and tokens["wrist"]["dino"].shape == (1, 256, 32)


def test_relevance_reads_the_prompts_own_rows_and_splits_per_camera(oft) -> None:
    adapter = oft.model.ttf
    assert adapter.prompt_start == 1 + 512 + 1
    prompt_length = 12  # BOS + 11 ids: 11 prompt rows, then 56 placeholder rows and </s>
    rows = prompt_length - 1 + 56 + 1
    probs = torch.zeros(1, 2, rows, 1 + 512 + 1 + rows)
    probs[:, :, :11, 1 + 3] = 1.0  # the prompt rows attend to primary patch 3
    probs[:, :, 11:, 1 + 256 + 5] = 1.0  # the placeholder rows (never prompt rows) to wrist patch 5
    text = adapter.scores(probs, prompt_length, "text", max_text_rows=35)
    assert text["primary"][0, 3] == 1.0 and text["primary"].sum() == 1.0 and text["wrist"].sum() == 0
    action = adapter.scores(probs, prompt_length, "action")  # the head's rows: the prompt's last, 55 placeholders
    assert action["primary"][0, 3] == pytest.approx(1 / 56) and action["wrist"][0, 5] == pytest.approx(55 / 56)


def test_a_state_for_other_cameras_or_layers_is_refused(oft, inputs) -> None:
    with pytest.raises(ValueError, match=r"the TTF state has cameras \['left', 'right'\]"):
        oft.model.step(*inputs, CameraFusion(preset("libero"), ("left", "right")))
    with pytest.raises(ValueError, match="attention_layer=40 but this decoder has 32 layers"):
        oft.model.step(*inputs, fusion(attention_layer=40))
