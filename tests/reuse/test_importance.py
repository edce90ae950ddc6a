import inspect

import pytest
import torch

from ttf_vla.fusion import StepCues, TemporalFusion
from ttf_vla.reuse import ImportanceFusion, VLACacheConfig, importance_ttf_config

N = 16


def tokens(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"dino": torch.randn(1, N, 3, generator=g), "siglip": torch.randn(1, N, 2, generator=g)}


def pixels(seed: int = 0) -> dict[str, torch.Tensor]:
    """Each tower's input, as the models pass it to every fusion (importance reads none of it)."""
    g = torch.Generator().manual_seed(100 + seed)
    return {t: torch.rand(1, 3, 4 * 14, 4 * 14, generator=g) for t in ("dino", "siglip")}


def pair(**changes):
    v = VLACacheConfig(num_patches=N, static_topk=8, evict_topk=4, **changes)
    ttf = importance_ttf_config(v, keyframe=3)
    return ImportanceFusion(ttf, v), v


def test_default_target_is_ttf_attention_only_with_k_n_minus_rate_n():
    fusion, v = pair(fused_share=0.25)
    reference = TemporalFusion(importance_ttf_config(v, keyframe=3))
    assert reference.config.mode == "attention" and reference.config.topk == N - 4
    g = torch.Generator().manual_seed(3)
    for step in range(7):
        scores = torch.rand(1, N, generator=g).round(decimals=1)  # ties on purpose
        x = tokens(step)
        ours, record = fusion.fuse(x, pixels(step))
        theirs, expected = reference.fuse(x, pixels(step))
        assert record.is_keyframe == expected.is_keyframe == (step % 3 == 0)
        assert all(torch.equal(record.recompute[t], expected.recompute[t]) for t in x)
        assert all(torch.equal(ours[t], theirs[t]) for t in x)
        if not record.is_keyframe:
            assert record.reused == {"dino": 4, "siglip": 4}  # exactly round(rate * N): a target
        fusion.observe_attention(scores)
        reference.observe_attention(scores)
    assert fusion.stats.fusion_rate == reference.stats.fusion_rate == pytest.approx(4 * 4 / (7 * N))


def test_cap_fuses_only_reusable_patches_least_important_first():
    fusion, _ = pair(fused_share=0.25, fusion_limit="cap")
    fusion.fuse(tokens(0), pixels(0), StepCues())
    scores = torch.arange(N, dtype=torch.float32)[None].flip(1)  # patch 0 most important
    fusion.observe_attention(scores)
    reusable = torch.zeros(1, N, dtype=torch.bool)
    reusable[0, [1, 5, 9, 12, 13, 14]] = True  # six candidates, cap 4: the four least important
    _, record = fusion.fuse(tokens(1), pixels(1), StepCues(reusable=reusable))
    assert (~record.recompute["dino"][0]).nonzero().flatten().tolist() == [9, 12, 13, 14]
    fusion.observe_attention(scores)
    reusable[:] = False
    reusable[0, 3] = True  # fewer candidates than the cap: only those
    _, record = fusion.fuse(tokens(2), pixels(2), StepCues(reusable=reusable))
    assert record.reused == {"dino": 1, "siglip": 1}


def test_similarity_ranking_fuses_the_most_similar_first():
    fusion, _ = pair(fused_share=0.125, fusion_rank="similarity")
    fusion.fuse(tokens(0), pixels(0))
    fusion.observe_attention(torch.rand(1, N))
    similarity = torch.linspace(0.0, 1.0, N)[None]
    _, record = fusion.fuse(tokens(1), pixels(1), StepCues(similarity=similarity))
    assert (~record.recompute["siglip"][0]).nonzero().flatten().tolist() == [14, 15]


def test_missing_scores_raise_and_reset_starts_over():
    fusion, _ = pair()
    fusion.fuse(tokens(0), pixels(0))
    with pytest.raises(RuntimeError, match="importance scores"):
        fusion.fuse(tokens(1), pixels(1))
    fusion.reset()
    _, record = fusion.fuse(tokens(1), pixels(1))
    assert record.is_keyframe and fusion.stats.queries == 1


def test_both_fusions_take_one_argument_list_and_only_the_mask_source_differs():
    _, v = pair(fused_share=0.25)
    config = importance_ttf_config(v, keyframe=3)
    plain, importance = TemporalFusion(config), ImportanceFusion(config, v)
    assert inspect.signature(type(importance).fuse) == inspect.signature(TemporalFusion.fuse)
    assert inspect.signature(type(importance).plan) == inspect.signature(TemporalFusion.plan)
    assert (plain.reuse_setting, importance.reuse_setting) == (None, "vla-cache+ttf")
    scores = torch.rand(1, N, generator=torch.Generator().manual_seed(5))
    for step in range(4):
        results = [fusion.fuse(tokens(step), pixels(step), None) for fusion in (plain, importance)]
        (fused_a, step_a), (fused_b, step_b) = results
        assert all(torch.equal(step_a.recompute[t], step_b.recompute[t]) for t in fused_a)
        assert all(torch.equal(fused_a[t], fused_b[t]) for t in fused_a)
        for fusion in (plain, importance):
            fusion.observe_attention(scores)
    assert plain.stats.to_dict() == importance.stats.to_dict()


def test_plan_then_apply_with_cues_is_fuse():
    fused, _ = pair(fused_share=0.25, fusion_limit="cap", fusion_rank="similarity")
    split, _ = pair(fused_share=0.25, fusion_limit="cap", fusion_rank="similarity")
    g = torch.Generator().manual_seed(7)
    for step in range(5):
        cues = StepCues(torch.rand(1, N, generator=g), torch.rand(1, N, generator=g) > 0.3)
        a, record = fused.fuse(tokens(step), pixels(step), cues)
        plan = split.plan(pixels(step), list(tokens(step)), cues)
        b = split.apply(tokens(step), plan, pixels(step))
        assert all(torch.equal(record.recompute[t], plan.recompute[t]) and torch.equal(a[t], b[t]) for t in a)
        scores = torch.rand(1, N, generator=g)
        fused.observe_attention(scores)
        split.observe_attention(scores)


def test_cues_go_only_to_a_source_that_follows_a_reuse_setting_and_must_fit():
    fusion, v = pair()
    plain = TemporalFusion(importance_ttf_config(v))
    with pytest.raises(ValueError, match="TTF's pixel and attention detectors, which reads none"):
        plain.fuse(tokens(0), pixels(0), StepCues(similarity=torch.rand(1, N)))
    assert plain.step == 0  # refused before any state changed
    with pytest.raises(ValueError, match=r"cues.reusable must be a bool \[1, 16\]"):
        fusion.fuse(tokens(0), pixels(0), StepCues(reusable=torch.ones(1, N)))
    with pytest.raises(ValueError, match=r"cues.similarity must be a \[1, 16\]"):
        fusion.fuse(tokens(0), pixels(0), StepCues(similarity=torch.rand(2, N)))


@pytest.mark.parametrize("changes, missing", [({"fusion_limit": "cap"}, "cues.reusable"),
                                              ({"fusion_rank": "similarity"}, "cues.similarity")])
def test_a_non_keyframe_without_the_cues_its_ranking_reads_raises(changes, missing):
    fusion, _ = pair(**changes)
    fusion.fuse(tokens(0), pixels(0))
    fusion.observe_attention(torch.rand(1, N))
    with pytest.raises(ValueError, match=missing):
        fusion.fuse(tokens(1), pixels(1), StepCues())
    assert fusion.step == 1
