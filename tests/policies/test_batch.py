"""act_batch: several episode streams in one forward give each stream what act() gives it alone."""

import numpy as np
import pytest
import torch

from ttf_vla.policies import OpenVLAPolicy, act_batch

INSTRUCTIONS = ("pick up the bbq sauce and place it in the basket", "open the drawer",
                "put both the alphabet soup and the tomato sauce in the basket and then close the lid")
KEY = "libero_object_no_noops"


def _frames(moving_frames, stream, steps):
    # Each stream sees its own sequence: the moving object, shifted in time and brightness.
    return [np.clip(moving_frames[(t + stream) % len(moving_frames)].astype(int) + 9 * stream, 0, 255).astype(np.uint8)
            for t in range(steps)]


@pytest.mark.parametrize("setting", ["off", "libero", "libero:refresh=rolling", "pixel-only", "attention-only:attention=action"])
def test_batched_streams_act_as_they_do_alone(tiny_checkpoint, moving_frames, setting):
    steps = 5
    frames = [_frames(moving_frames, s, steps) for s in range(len(INSTRUCTIONS))]
    alone = [OpenVLAPolicy(tiny_checkpoint, setting) for _ in INSTRUCTIONS]
    together = [OpenVLAPolicy(tiny_checkpoint, setting) for _ in INSTRUCTIONS]
    for t in range(steps):
        expected = [p.act(frames[s][t], INSTRUCTIONS[s], KEY) for s, p in enumerate(alone)]
        got = act_batch(together, [frames[s][t] for s in range(len(INSTRUCTIONS))], list(INSTRUCTIONS), [KEY] * 3)
        for a, b in zip(alone, together):
            assert b.last.batch == len(INSTRUCTIONS) and b.last.step == a.last.step == t
            assert b.last.token_ids == a.last.token_ids
            assert b.last.recompute == a.last.recompute
            assert torch.allclose(b.last.first_logits, a.last.first_logits, atol=1e-4)
        assert all(np.array_equal(e, g) for e, g in zip(expected, got))
    if setting != "off":
        assert any(p.stats.reused_slots for p in together)  # TTF reused tokens, so the rows mattered


def test_a_stream_with_ttf_switched_off_batches_beside_ttf_streams(tiny_checkpoint, moving_frames):
    frames = [_frames(moving_frames, s, 3) for s in range(2)]
    base, ttf = OpenVLAPolicy(tiny_checkpoint, "off"), OpenVLAPolicy(tiny_checkpoint, "libero")
    plain, fused = OpenVLAPolicy(tiny_checkpoint, "libero"), OpenVLAPolicy(tiny_checkpoint, "libero")
    for t in range(3):
        base.act(frames[0][t], INSTRUCTIONS[0], KEY)
        ttf.act(frames[1][t], INSTRUCTIONS[1], KEY)
        with plain.ttf_disabled():
            act_batch([plain, fused], [frames[0][t], frames[1][t]], list(INSTRUCTIONS[:2]), [KEY] * 2)
        assert plain.last.token_ids == base.last.token_ids and fused.last.token_ids == ttf.last.token_ids
    assert plain.fusion.step == 0 and fused.fusion.step == 3


def test_what_cannot_batch_is_refused(tiny_checkpoint, moving_frames):
    image, policy = moving_frames[0], OpenVLAPolicy(tiny_checkpoint, "libero")
    with pytest.raises(ValueError, match="ttf-kqv keep a decoder cache per stream and do not batch"):
        act_batch([policy, OpenVLAPolicy(tiny_checkpoint, "ttf-kqv")], [image, image], ["a", "b"])
    with pytest.raises(ValueError, match="appears twice"):
        act_batch([policy, policy], [image, image], ["a", "b"])
    with pytest.raises(ValueError, match="one image, instruction and unnorm key per policy"):
        act_batch([policy], [image, image], ["a"])
    assert policy.step == 0  # nothing ran
