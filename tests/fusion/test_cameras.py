"""TTF over two cameras: each camera's own masks, keyframes together, a per-camera or a joint top-k."""

import pytest
import torch

from ttf_vla.fusion import CameraFusion, TemporalFusion, joint_topk_masks, preset

N = 256
TOWERS = {"dino": 8, "siglip": 12}
CAMERAS = ("primary", "wrist")


def tokens(seed):
    g = torch.Generator().manual_seed(seed)
    return {t: torch.randn(1, N, d, generator=g) for t, d in TOWERS.items()}


def image(seed):
    return torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(seed))


def pixels(still, moving, step):
    """The primary camera sees a still scene; the wrist camera a new image every step."""
    return {"primary": {t: still.clone() for t in TOWERS}, "wrist": {t: moving(step) for t in TOWERS}}


def test_each_camera_follows_its_own_motion_and_keyframes_fall_together():
    fusion = CameraFusion(preset("pixel-only"), CAMERAS)  # K = 3
    still = image(0)
    for step in range(4):
        fused, steps = fusion.fuse({c: tokens(10 * step + i) for i, c in enumerate(CAMERAS)},
                                   pixels(still, lambda s: image(100 + s), step))
        assert steps["primary"].is_keyframe == steps["wrist"].is_keyframe == (step in (0, 3))
        if step in (1, 2):
            assert not steps["primary"].recompute["dino"].any()  # nothing moved: every token kept
            assert steps["wrist"].recompute["dino"].all()  # everything moved: every token fresh
    stats = fusion.stats
    assert stats.queries == 4 and stats.keyframes == 2  # one query per step, not per camera
    assert fusion.stats_per_camera["primary"].reused_slots == 2 * 2 * N and fusion.stats_per_camera["wrist"].reused_slots == 0
    assert stats.total_slots == 4 * 2 * 2 * N and set(stats.reused_per_tower) == {"primary.dino", "primary.siglip", "wrist.dino", "wrist.siglip"}
    assert stats.fusion_rate == pytest.approx(2 * 2 * N / (4 * 2 * 2 * N))


def relevance(favoured: list[int], scale: float):
    scores = torch.zeros(1, N)
    scores[0, favoured] = scale
    return scores


@pytest.mark.parametrize("scope", ["camera", "joint"])
def test_top_k_per_camera_or_over_both(scope):
    config = preset("attention-only").replace(topk=4, topk_scope=scope)
    fusion = CameraFusion(config, CAMERAS)
    still = image(0)
    fusion.fuse({c: tokens(i) for i, c in enumerate(CAMERAS)}, pixels(still, lambda s: still, 0))
    # The wrist's patches are all more relevant than the primary's: a joint top-k of 8 gives it 6 of them.
    fusion.observe_attention({"primary": relevance([1, 2, 3, 4, 5], 0.1), "wrist": relevance([10, 11, 12, 13, 14, 15], 0.5)})
    _, steps = fusion.fuse({c: tokens(5 + i) for i, c in enumerate(CAMERAS)}, pixels(still, lambda s: still, 1))
    kept = {c: steps[c].attention_topk[0].nonzero().flatten().tolist() for c in CAMERAS}
    if scope == "camera":
        assert kept == {"primary": [1, 2, 3, 4], "wrist": [10, 11, 12, 13]}
    else:
        assert kept == {"primary": [1, 2], "wrist": [10, 11, 12, 13, 14, 15]}
    assert all(steps[c].recompute["siglip"][0].nonzero().flatten().tolist() == kept[c] for c in CAMERAS)


def test_joint_top_k_is_the_top_k_of_the_concatenation():
    g = torch.Generator().manual_seed(4)
    a, b = torch.rand(3, 16, generator=g), torch.rand(3, 16, generator=g)
    a[0, :4] = b[0, :4] = 2.0  # ties across cameras go to the first camera
    masks = joint_topk_masks([a, b], 6)
    assert all(int(m.sum()) == 6 for m in torch.cat(masks, dim=1))
    assert masks[0][0, :4].all() and masks[1][0, :2].all() and not masks[1][0, 2:4].any()
    # Each camera's share equals its own top-k with that share (what TemporalFusion would pick).
    for row in range(3):
        for mask, scores in zip(masks, (a, b)):
            share = int(mask[row].sum())
            order = torch.sort(scores[row], descending=True, stable=True).indices[:share]
            assert set(order.tolist()) == set(mask[row].nonzero().flatten().tolist())


def test_reset_and_history_and_bad_calls():
    fusion = CameraFusion(preset("libero"), CAMERAS, keep_history=True)
    still = image(0)
    for step in range(2):
        fusion.fuse({c: tokens(step) for c in CAMERAS}, pixels(still, lambda s: still, step))
        fusion.observe_attention({c: torch.rand(1, N) for c in CAMERAS})
    assert len(fusion.history) == 2 and set(fusion.history[1]) == set(CAMERAS)
    fusion.reset()
    assert fusion.step == 0 and fusion.next_is_keyframe and fusion.stats.queries == 0
    with pytest.raises(ValueError, match=r"tokens name cameras \['primary'\]; this stream has \['primary', 'wrist'\]"):
        fusion.fuse({"primary": tokens(0)}, pixels(still, lambda s: still, 0))
    with pytest.raises(ValueError, match="cameras must be distinct"):
        CameraFusion(preset("libero"), ("a", "a"))
    with pytest.raises(ValueError, match="topk_scope 'global' is unknown; accepted: camera, joint"):
        preset("libero").replace(topk_scope="global")
    single = TemporalFusion(preset("libero"))
    single.fuse(tokens(0), {t: still for t in TOWERS})
    with pytest.raises(ValueError, match="a given top-k must be a bool mask"):
        single.observe_attention(torch.rand(1, N), topk=torch.ones(1, N))


@pytest.mark.parametrize("fused", ["primary", "wrist"])
def test_a_camera_left_out_is_recomputed_at_every_step_and_the_other_fuses_as_alone(fused):
    still = image(0)
    config = preset("pixel-only").replace(cameras=fused)
    both, alone = CameraFusion(config, CAMERAS), TemporalFusion(config)
    for step in range(4):
        feed = {c: tokens(10 * step + i) for i, c in enumerate(CAMERAS)}
        views = pixels(still, lambda s: still if s < 2 else image(100 + s), step)  # the wrist moves from step 2
        fused_tokens, steps = both.fuse(feed, views)
        expected, expected_step = alone.fuse(feed[fused], views[fused])
        other = next(c for c in CAMERAS if c != fused)
        assert all(torch.equal(fused_tokens[fused][t], expected[t]) for t in TOWERS)
        assert steps[fused].is_keyframe == expected_step.is_keyframe == (step in (0, 3))
        assert all(steps[other].recompute[t].all() for t in TOWERS) and all(torch.equal(fused_tokens[other][t], feed[other][t]) for t in TOWERS)
        both.observe_attention({c: torch.rand(1, N) for c in CAMERAS})
        alone.observe_attention(torch.rand(1, N))
    assert both.stats.keyframes == 2 and both.stats_per_camera[other].reused_slots == 0
    assert both.stats.reused_slots == alone.stats.reused_slots > 0 and both.stats.total_slots == 2 * alone.stats.total_slots
    with pytest.raises(ValueError, match="cameras='hand' names hand, which this stream lacks; its cameras: primary, wrist"):
        CameraFusion(preset("libero").replace(cameras="hand"), CAMERAS)
    with pytest.raises(ValueError, match="cameras must be 'all' or camera names joined by '/'"):
        preset("libero").replace(cameras="primary/")


def test_the_default_scope_and_cameras_leave_the_recorded_config_as_it_was():
    assert "topk_scope" not in preset("libero").to_dict() and "cameras" not in preset("libero").to_dict()
    assert preset("libero").replace(topk_scope="joint").to_dict()["topk_scope"] == "joint"
    assert preset("libero").replace(cameras="primary").to_dict()["cameras"] == "primary"
