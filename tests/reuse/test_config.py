"""The setting configs: VLA-Cache's defaults and validation, and what an InferenceSetting may combine."""

import pytest

from ttf_vla.fusion import preset
from ttf_vla.reuse import VLACacheConfig, importance_ttf_config
from ttf_vla.settings import InferenceSetting


def test_vla_cache_defaults_are_the_papers_numbers():
    v = VLACacheConfig()
    assert (v.static_threshold, v.static_topk, v.evict_topk, v.attention_layer) == (0.996, 130, 120, 15)
    assert (v.reuse_layers, v.growth_factor, v.max_text_rows, v.patch_size) == ((2, 6, 9, 11), 0.55, 35, 14)
    assert (v.fused_share, v.fusion_limit, v.fusion_rank, v.fused_per_step) == (0.3, "target", "importance", 77)


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(static_threshold=1.5), "static_threshold"),
        (dict(static_topk=257), "static_topk"),
        (dict(evict_topk=-1), "evict_topk"),
        (dict(reuse_layers=()), "reuse_layers"),
        (dict(reuse_layers=(6, 2)), "strictly increasing"),
        (dict(reuse_layers=[2, 6]), "tuple"),
        (dict(growth_factor=1.2), "growth_factor"),
        (dict(fused_share=-0.1), "fused_share"),
        (dict(fusion_limit="soft"), "fusion_limit 'soft' is unknown; accepted: target, cap"),
        (dict(fusion_rank="random"), "fusion_rank"),
        (dict(max_text_rows=0), "max_text_rows"),
    ],
)
def test_invalid_vla_cache_values_raise(changes, message):
    with pytest.raises(ValueError, match=message):
        VLACacheConfig(**changes)


def test_setting_consistency_is_checked():
    with pytest.raises(ValueError, match="needs a TTF config"):
        InferenceSetting(kv_reuse=True)
    with pytest.raises(ValueError, match="pick one"):
        InferenceSetting(ttf=preset("libero"), vla_cache=VLACacheConfig(), kv_reuse=True)
    with pytest.raises(ValueError, match="reuse_towers needs kv_reuse"):
        InferenceSetting(ttf=preset("libero"), reuse_towers=True)
    with pytest.raises(ValueError, match="importance_ttf_config"):
        InferenceSetting(ttf=preset("libero"), vla_cache=VLACacheConfig())
    v = VLACacheConfig(fused_share=0.5)
    assert InferenceSetting(ttf=importance_ttf_config(v, 4), vla_cache=v).ttf.topk == 128
