"""TTF on pi0: per camera on SigLIP's tokens before the projector, relevance from one prefix layer's prompt rows; the
suffix untouched, so a keyframe is the TTF-off step exactly."""

from __future__ import annotations

import pytest
import torch

from ttf_vla.fusion import CameraFusion, preset
from ttf_vla.models.pi0.adapter import Pi0Inputs
from ttf_vla.models.pi0.gemma import PrefixCapture

from .conftest import EMPTY, PRIMARY, WRIST, query

LIBERO = preset("libero").replace(attention_layer=2)  # tiny pi0 has 4 layers


def fusion(config=LIBERO, cameras=(PRIMARY, WRIST)):
    return CameraFusion(config, list(cameras), keep_history=True)


def vision_tokens(pi0, images):
    """SigLIP's tokens per camera before the projector (the adapter's touch point 1; the prompt is not read)."""
    return pi0.model.ttf.vision_tokens(Pi0Inputs(images, None, None))


def run(pi0, images, q, state=None, fuse=None):
    _, tokens, mask, s, noise = q
    return pi0.model.step(images, None, tokens, mask, s if state is None else state, noise, fuse)


def test_a_keyframe_equals_the_ttf_off_step_bit_for_bit(pi0):
    ttf = fusion()
    q = query(pi0, seed=0)
    for t in range(4):  # keyframes at 0 and 3 (K = 3); each frame changes the top two patch rows a little more
        images = {c: x.clone() for c, x in q[0].items()}
        for x in images.values():
            x[:, :, :28] = (x[:, :, :28] + 0.3 * t).clamp(-1, 1)
        out = run(pi0, images, q, fuse=ttf)
        assert all(s.is_keyframe for s in out.fusion.values()) == (t % 3 == 0)
        off = run(pi0, images, q).actions
        if t % 3 == 0:
            assert torch.equal(out.actions, off)
        else:  # reused tokens (the old frame's) move the chunk: the comparison can tell
            assert sum(int(s.reused["siglip"]) for s in out.fusion.values()) > 0
            assert not torch.equal(out.actions, off)


def test_each_camera_reuses_against_its_own_previous_frame(pi0):
    """Pixel-only: the primary view still, the wrist view changed in one 14 x 14 patch; at step 1 the primary reuses
    every token, the wrist recomputes that patch alone; the reused tokens are the previous frame's exactly."""
    ttf = fusion(LIBERO.replace(mode="pixel"))
    q0 = query(pi0, seed=0)
    first = q0[0]
    run(pi0, first, q0, fuse=ttf)
    second = {PRIMARY: first[PRIMARY].clone(), WRIST: first[WRIST].clone()}
    second[WRIST][:, :, 14:28, 28:42] = -first[WRIST][:, :, 14:28, 28:42]  # patch row 1, column 2 -> index 18
    out = run(pi0, second, q0, fuse=ttf)
    recompute = {c: s.recompute["siglip"][0] for c, s in out.fusion.items()}
    assert not recompute[PRIMARY].any()
    assert recompute[WRIST].nonzero().flatten().tolist() == [18]
    before = vision_tokens(pi0, first)
    now = vision_tokens(pi0, second)
    fused = {c: ttf.cameras[c]._tokens["siglip"] for c in (PRIMARY, WRIST)}
    assert torch.equal(fused[PRIMARY], before[PRIMARY]["siglip"])
    keep = torch.ones(256, dtype=torch.bool)
    keep[18] = False
    assert torch.equal(fused[WRIST][:, keep], before[WRIST]["siglip"][:, keep])
    assert torch.equal(fused[WRIST][:, 18], now[WRIST]["siglip"][:, 18])
    # Each camera against its own frame: swap the views, and both differ from their own previous one.
    swapped = run(pi0, {PRIMARY: second[WRIST], WRIST: second[PRIMARY]}, q0, fuse=ttf)
    assert all(s.recompute["siglip"].sum() > 200 for s in swapped.fusion.values())


def test_an_absent_camera_is_skipped(pi0):
    q = query(pi0, seed=1)
    ttf = fusion()
    out = run(pi0, q[0], q, fuse=ttf)
    assert set(out.fusion) == {PRIMARY, WRIST}  # the empty third slot is neither fused nor computed
    given_but_masked = dict(q[0], **{EMPTY: torch.rand(1, 3, 224, 224)})
    _, tokens, mask, state, noise = q
    masked = pi0.model.step(given_but_masked, {EMPTY: torch.tensor([False])}, tokens, mask, state, noise)
    assert torch.equal(masked.actions, run(pi0, q[0], q).actions)  # its pixels never reach the chunk
    with pytest.raises(ValueError, match="an absent one is not"):
        run(pi0, q[0], q, fuse=fusion(cameras=(PRIMARY, WRIST, EMPTY)))
    with pytest.raises(ValueError, match="an absent one is not"):  # the wrist missing from this step
        run(pi0, {PRIMARY: q[0][PRIMARY]}, q, fuse=fusion())


def test_relevance_reads_the_prompts_real_rows_at_each_cameras_patches(pi0):
    q = query(pi0, seed=2)
    ttf = fusion(LIBERO.replace(mode="attention"))
    captured = {}
    original = ttf.observe_attention
    ttf.observe_attention = lambda scores: (captured.update(scores), original(scores))
    run(pi0, q[0], q, fuse=ttf)
    assert set(captured) == {PRIMARY, WRIST} and all(s.shape == (1, 256) for s in captured.values())
    # By hand: layer 2's probabilities over heads and the real prompt rows (capped at 35), at each camera's columns.
    capture = PrefixCapture(2, slice(3 * 256, 3 * 256 + 48))
    images, tokens, mask, state, noise = q
    masks = {c: torch.tensor([c in images]) for c in pi0.model.cameras}
    embeds, pad = pi0.model.embed_prefix(vision_tokens(pi0, images), masks, tokens, mask)
    pi0.model.prefill(embeds, pad, capture)
    rows = min(int(mask.sum()), 35)
    by_hand = capture.probs.mean(1)[0, :rows].mean(0)
    torch.testing.assert_close(captured[PRIMARY][0], by_hand[:256], atol=1e-7, rtol=0)
    torch.testing.assert_close(captured[WRIST][0], by_hand[256:512], atol=1e-7, rtol=0)
    assert float(by_hand[512:768].abs().max()) == 0.0  # the masked slot gets no attention at all


def test_missing_attention_weights_raise(pi0, monkeypatch):
    q = query(pi0, seed=3)
    ttf = fusion()
    monkeypatch.setattr(PrefixCapture, "observe", lambda self, *args: None)
    with pytest.raises(RuntimeError, match="attention probabilities, but none were captured"):
        run(pi0, q[0], q, fuse=ttf)
    monkeypatch.undo()
    ttf.reset()
    ttf.fuse(vision_tokens(pi0, q[0]), dict(q[0]))  # a step that never observed attention
    with pytest.raises(RuntimeError, match="attention scores, but none were observed"):
        run(pi0, q[0], q, fuse=ttf)


def test_settings_pi0_cannot_run_are_refused(pi0):
    q = query(pi0, seed=4)
    with pytest.raises(ValueError, match="attention_layer=4 but pi0's decoders have 4 layers"):
        run(pi0, q[0], q, fuse=fusion(LIBERO.replace(attention_layer=4)))
    with pytest.raises(ValueError, match="attention_source='text'"):
        run(pi0, q[0], q, fuse=fusion(LIBERO.replace(attention_source="action")))


def test_one_state_per_row_is_checked(pi0):
    q = query(pi0, seed=5, batch=2)
    ttf = fusion()
    with pytest.raises(ValueError, match=r"one CameraFusion \(or None\) per row \(2\); got 1 items"):
        run(pi0, q[0], q, fuse=[ttf])
    with pytest.raises(ValueError, match="one TTF state appears twice in the batch"):
        run(pi0, q[0], q, fuse=[ttf, ttf])
    out = run(pi0, q[0], q, fuse=[None, ttf])
    assert out.fusion[0] is None and set(out.fusion[1]) == {PRIMARY, WRIST}
    assert out.fusion[1][PRIMARY].recompute["siglip"].shape == (1, 256)  # its own row only


def test_the_prefix_stops_at_the_last_layers_kv_and_its_capture_is_unchanged(pi0):
    from ttf_vla.models.pi0.gemma import PrefixCache, attention_mask_2d, joint_layers

    model = pi0.model
    images, tokens, mask, state, noise = query(pi0, seed=6)
    masks = {c: torch.tensor([c in images]) for c in model.cameras}
    embeds, pad = model.embed_prefix(vision_tokens(pi0, images), masks, tokens, mask)
    rows = slice(3 * 256, 3 * 256 + 48)
    short, full = PrefixCapture(3, rows), PrefixCapture(3, rows)
    cache = model.prefill(embeds, pad, short)
    reference = PrefixCache()
    positions = torch.cumsum(pad.long(), 1) - 1
    out = joint_layers((model.language, model.expert), (embeds, None), positions,
                       attention_mask_2d(pad, torch.zeros_like(positions)), model.config.rope_theta, reference,
                       write_cache=True, capture=full)
    assert out[0] is not None and torch.equal(short.probs, full.probs)
    assert all(torch.equal(a, b) for a, b in zip(cache.k + cache.v, reference.k + reference.v))
