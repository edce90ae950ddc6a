import pytest
import torch

from ttf_vla.fusion import DetectorMasks, SourceMasks, StepCues, TemporalFusion, preset

N = 256
TOWERS = {"dino": 8, "siglip": 12}


def tokens(seed):
    g = torch.Generator().manual_seed(seed)
    return {t: torch.randn(1, N, d, generator=g) for t, d in TOWERS.items()}


def still_pixels():
    torch.manual_seed(1)
    image = torch.rand(1, 3, 224, 224)
    return {t: image.clone() for t in TOWERS}


def scores_favouring(patches):
    scores = torch.zeros(1, N)
    scores[0, patches] = 1.0
    return scores


def run(fusion, steps, pixels_at=lambda s: still_pixels(), scores=None):
    records = []
    for s in range(steps):
        _, record = fusion.fuse(tokens(s), pixels_at(s))
        records.append(record)
        if fusion.needs_attention:
            fusion.observe_attention(scores if scores is not None else torch.rand(1, N))
    return records


def test_static_sequence_attention_only_fusion_rate_is_exact():
    fusion = TemporalFusion(preset("attention-only"))  # k = 70, K = 3
    records = run(fusion, 30)
    assert [r.is_keyframe for r in records[:7]] == [True, False, False, True, False, False, True]
    assert all(r.reused == {"dino": 186, "siglip": 186} for r in records if not r.is_keyframe)
    assert fusion.stats.fusion_rate == pytest.approx(2 / 3 * 186 / 256, abs=0)
    assert fusion.stats.reused_slots == 20 * 2 * 186 and fusion.stats.total_slots == 30 * 512


def test_hybrid_recomputes_changed_or_attended_patches_and_reuses_the_rest():
    fusion = TemporalFusion(preset("libero").replace(topk=2))
    base = still_pixels()

    def pixels_at(step):
        moved = {t: x.clone() for t, x in base.items()}
        if step == 1:
            moved["dino"][:, :, 0:14, 28:42] += 0.5  # patch 2 changes in the DINO view only
        return moved

    first, _ = fusion.fuse(tokens(0), pixels_at(0))
    fusion.observe_attention(scores_favouring([10, 20]))
    second, step1 = fusion.fuse(tokens(1), pixels_at(1))
    assert torch.nonzero(step1.recompute["dino"][0]).flatten().tolist() == [2, 10, 20]
    assert torch.nonzero(step1.recompute["siglip"][0]).flatten().tolist() == [10, 20]
    # A reused token is the previous fused token; a recomputed one is fresh.
    for tower in TOWERS:
        fresh = step1.recompute[tower][0]
        assert torch.equal(second[tower][0, fresh], tokens(1)[tower][0, fresh])
        assert torch.equal(second[tower][0, ~fresh], first[tower][0, ~fresh])
        assert not torch.equal(second[tower][0, ~fresh], tokens(1)[tower][0, ~fresh])


def test_fused_tokens_carry_over_from_the_previous_fused_output():
    fusion = TemporalFusion(preset("attention-only").replace(keyframe=10, topk=1))
    scores = scores_favouring([0])
    outputs = []
    for s in range(3):
        fused, _ = fusion.fuse(tokens(s), still_pixels())
        fusion.observe_attention(scores)
        outputs.append(fused["dino"])
    # Patch 5 was never recomputed after step 0: it is still step 0's token at step 2.
    assert torch.equal(outputs[2][0, 5], tokens(0)["dino"][0, 5])
    assert torch.equal(outputs[2][0, 0], tokens(2)["dino"][0, 0])


def test_shared_pixel_mask_applies_to_all_towers():
    fusion = TemporalFusion(preset("paper-literal").replace(mode="pixel"))
    image = torch.rand(1, 3, 224, 224)
    fusion.fuse(tokens(0), image)
    moved = image.clone()
    moved[:, :, 14:28, 0:14] = 1 - moved[:, :, 14:28, 0:14]
    _, record = fusion.fuse(tokens(1), moved)
    assert torch.nonzero(record.recompute["dino"][0]).flatten().tolist() == [16]
    assert torch.equal(record.recompute["dino"], record.recompute["siglip"])


def test_reset_restores_a_fresh_episode():
    fusion = TemporalFusion(preset("libero"), keep_history=True)
    run(fusion, 4)
    fusion.reset()
    assert fusion.step == 0 and fusion.stats.queries == 0 and fusion.history == []
    assert fusion.next_is_keyframe
    _, record = fusion.fuse(tokens(9), still_pixels())
    assert record.is_keyframe and record.reused == {"dino": 0, "siglip": 0}


def test_missing_attention_raises_instead_of_recomputing_everything():
    fusion = TemporalFusion(preset("libero"))
    fusion.fuse(tokens(0), still_pixels())
    with pytest.raises(RuntimeError, match="attention"):
        fusion.fuse(tokens(1), still_pixels())


def test_pixel_only_needs_no_attention():
    fusion = TemporalFusion(preset("pixel-only"))
    assert not fusion.needs_attention
    records = run(fusion, 3)
    assert records[1].reused == {"dino": 256, "siglip": 256}


def test_bad_inputs_raise():
    fusion = TemporalFusion(preset("libero"))
    with pytest.raises(ValueError, match=r"\[B, 256, D\]"):
        fusion.fuse({"dino": torch.zeros(1, 100, 4)}, {"dino": torch.zeros(1, 3, 224, 224)})
    with pytest.raises(ValueError, match="pixels name towers"):
        fusion.fuse(tokens(0), {"dino": torch.zeros(1, 3, 224, 224)})
    with pytest.raises(ValueError, match=r"\[B, 256\]"):
        fusion.observe_attention(torch.zeros(1, 10))
    fusion.fuse(tokens(0), still_pixels())
    with pytest.raises(ValueError, match="reset"):
        two = {t: torch.zeros(2, N, d) for t, d in TOWERS.items()}
        fusion.fuse(two, {t: torch.zeros(2, 3, 224, 224) for t in TOWERS})


def test_stats_add_up_across_episodes():
    a, b = TemporalFusion(preset("attention-only")), TemporalFusion(preset("attention-only"))
    run(a, 3)
    run(b, 6)
    total = a.stats + b.stats
    assert total.queries == 9 and total.keyframes == 3
    assert total.fusion_rate == pytest.approx(6 * 2 * 186 / (9 * 512), abs=0)


def test_a_rolling_refresh_has_one_keyframe_and_refreshes_index_mod_k():
    fusion = TemporalFusion(preset("pixel-only").replace(refresh="rolling", keyframe=3))  # still frames: no detector fires
    records = run(fusion, 7)
    assert [r.is_keyframe for r in records] == [True] + [False] * 6
    for record in records[1:]:
        expected = [i for i in range(N) if i % 3 == record.step % 3]
        assert all(torch.nonzero(mask[0]).flatten().tolist() == expected for mask in record.recompute.values())
        assert torch.equal(record.refreshed[0], record.recompute["dino"][0])
    # Fusion rate as for keyframes: reused / all slots, step 0 reusing none.
    reused = sum(N - len([i for i in range(N) if i % 3 == s % 3]) for s in range(1, 7))
    assert fusion.stats.fusion_rate == pytest.approx(reused / (7 * N), abs=0) and fusion.stats.keyframes == 1


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_no_patch_goes_k_steps_without_a_recompute_either_way(k):
    for refresh in ("keyframe", "rolling"):
        fusion = TemporalFusion(preset("libero").replace(refresh=refresh, keyframe=k, topk=4))
        records = run(fusion, 4 * k + 3)
        last = torch.zeros(N, dtype=torch.long)  # the step each patch was last recomputed at
        for record in records:
            fresh = record.recompute["dino"][0] & record.recompute["siglip"][0]
            assert int((record.step - last).max()) <= k, (refresh, record.step)
            last[fresh] = record.step


def test_rolling_detectors_still_add_their_patches_and_reset_starts_over():
    fusion = TemporalFusion(preset("attention-only").replace(refresh="rolling", topk=2))
    fusion.fuse(tokens(0), still_pixels())
    fusion.observe_attention(scores_favouring([1, 2]))
    _, step1 = fusion.fuse(tokens(1), still_pixels())
    assert torch.nonzero(step1.recompute["dino"][0]).flatten().tolist() == sorted({1, 2} | set(range(1, N, 3)))
    fusion.reset()
    assert fusion.next_is_keyframe


def test_refresh_is_validated():
    with pytest.raises(ValueError, match="refresh 'sometimes' is unknown; accepted: keyframe, rolling"):
        preset("libero").replace(refresh="sometimes")


class EveryOtherPatch:
    """A mask source of the test's own: recompute the even patches, whatever the pixels and scores."""

    label = "every other patch"
    reuse_setting = "a-reuse-setting"

    def needs_attention(self, config):
        return False

    def masks(self, config, towers, batch, pixels, previous_pixels, scores, topk, cues):
        self.cues = cues
        even = (torch.arange(config.num_patches) % 2 == 0).expand(batch, -1)
        return SourceMasks({t: even for t in towers})


def test_a_mask_source_decides_only_the_non_keyframe_masks():
    source = EveryOtherPatch()
    fusion = TemporalFusion(preset("libero").replace(refresh="rolling", keyframe=3), source=source)
    assert fusion.source is source and fusion.reuse_setting == "a-reuse-setting" and not fusion.needs_attention
    records = run(fusion, 4)
    assert records[0].is_keyframe and records[0].reused == {"dino": 0, "siglip": 0}
    for record in records[1:]:  # the source's patches, and the rolling refresh's on top: TemporalFusion's own
        expected = [i for i in range(N) if i % 2 == 0 or i % 3 == record.step % 3]
        assert all(torch.nonzero(m[0]).flatten().tolist() == expected for m in record.recompute.values())
        assert record.pixel_changed is None and record.attention_topk is None
    cues = StepCues(similarity=torch.rand(1, N))
    fusion.fuse(tokens(5), still_pixels(), cues)
    assert source.cues is cues  # handed through as given
    assert isinstance(TemporalFusion(preset("libero")).source, DetectorMasks)  # TTF's detectors by default
