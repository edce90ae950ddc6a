import pytest

from ttf_vla.fusion import parse_ttf, parse_ttf_list, preset
from ttf_vla.reuse import InferenceSetting, VLACacheConfig, importance_ttf_config, parse_setting


def test_vla_cache_defaults_are_the_papers_numbers():
    v = VLACacheConfig()
    assert (v.static_threshold, v.static_topk, v.evict_topk, v.attention_layer) == (0.996, 130, 120, 15)
    assert (v.reuse_layers, v.growth_factor, v.max_text_rows, v.patch_size) == ((2, 6, 9, 11), 0.55, 35, 14)
    assert (v.fusion_rate, v.fusion_limit, v.fusion_rank, v.fused_per_step) == (0.3, "target", "importance", 77)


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
        (dict(fusion_rate=-0.1), "fusion_rate"),
        (dict(fusion_limit="soft"), "fusion_limit 'soft' is unknown; accepted: target, cap"),
        (dict(fusion_rank="random"), "fusion_rank"),
        (dict(max_text_rows=0), "max_text_rows"),
    ],
)
def test_invalid_vla_cache_values_raise(changes, message):
    with pytest.raises(ValueError, match=message):
        VLACacheConfig(**changes)


def test_parse_the_three_new_settings_with_overrides():
    plain = parse_setting("vla-cache")
    assert plain.kind == "vla-cache" and plain.ttf is None and plain.vla_cache == VLACacheConfig()
    tuned = parse_setting("vla-cache:layer=6,layers=2/4,evict=100,sim=0.99,growth=0.5")
    assert (tuned.vla_cache.attention_layer, tuned.vla_cache.reuse_layers) == (6, (2, 4))
    assert (tuned.vla_cache.evict_topk, tuned.vla_cache.static_threshold, tuned.vla_cache.growth_factor) == (100, 0.99, 0.5)

    both = parse_setting("vla-cache+ttf")
    assert both.kind == "vla-cache+ttf" and both.ttf.keyframe == 3
    # TTF's view of it: attention-only on VLA-Cache's scores, k = 256 - round(0.3 * 256)
    assert (both.ttf.mode, both.ttf.topk, both.ttf.attention_layer) == ("attention", 256 - 77, 15)
    goal = parse_setting("vla-cache+ttf:rate=0.5,K=5,layer=6")
    assert (goal.vla_cache.fusion_rate, goal.ttf.topk, goal.ttf.keyframe, goal.ttf.attention_layer) == (0.5, 128, 5, 6)
    assert parse_setting("vla-cache+ttf:limit=cap,rank=similarity").vla_cache.fusion_limit == "cap"

    kqv = parse_setting("ttf-kqv")
    assert kqv.kind == "ttf-kqv" and kqv.kv_reuse and not kqv.reuse_towers and kqv.ttf == preset("libero")
    tuned = parse_setting("ttf-kqv:keyframe=5,k=100,towers=1")
    assert (tuned.ttf.keyframe, tuned.ttf.topk, tuned.reuse_towers) == (5, 100, True)


def test_old_labels_and_objects_parse_to_settings_too():
    assert parse_setting("off") == InferenceSetting() and parse_setting(None).kind == "off"
    assert parse_setting("libero:K=5").ttf == parse_ttf("libero:K=5")
    assert parse_setting(preset("pixel-only")).kind == "ttf"
    setting = parse_setting("ttf-kqv")
    assert parse_setting(setting) is setting


@pytest.mark.parametrize(
    "label, message",
    [
        ("vla-cache:rate=0.5", "applies to vla-cache\\+ttf only"),
        ("vla-cache:keyframe=3", "VLA-Cache has no keyframes"),
        ("vla-cache:speed=2", "bad override"),
        ("vla-cache+ttf:topk=10", "bad override"),
        ("vla-cache:layers=2,6", "write key=value"),
        ("vla-cache:layers=a/b", "separated by '/'"),
        ("ttf-kqv:towers=maybe", "expected 1/0"),
        ("ttf-kqv:keyframe=0", "keyframe"),
        ("vla-cache+ttf:rate=2", "fusion_rate"),
    ],
)
def test_bad_settings_fail_clearly(label, message):
    with pytest.raises(ValueError, match=message):
        parse_setting(label)


def test_setting_consistency_is_checked():
    with pytest.raises(ValueError, match="needs a TTF config"):
        InferenceSetting(kv_reuse=True)
    with pytest.raises(ValueError, match="pick one"):
        InferenceSetting(ttf=preset("libero"), vla_cache=VLACacheConfig(), kv_reuse=True)
    with pytest.raises(ValueError, match="reuse_towers needs kv_reuse"):
        InferenceSetting(ttf=preset("libero"), reuse_towers=True)
    with pytest.raises(ValueError, match="importance_ttf_config"):
        InferenceSetting(ttf=preset("libero"), vla_cache=VLACacheConfig())
    v = VLACacheConfig(fusion_rate=0.5)
    assert InferenceSetting(ttf=importance_ttf_config(v, 4), vla_cache=v).ttf.topk == 128


def test_parse_ttf_list_accepts_the_new_labels_with_overrides():
    settings = parse_ttf_list("off,libero,vla-cache,vla-cache+ttf:rate=0.5,K=4,ttf-kqv:keyframe=5,towers=1")
    labels = [label for label, _ in settings]
    assert labels == ["off", "libero", "vla-cache", "vla-cache+ttf:rate=0.5,K=4", "ttf-kqv:keyframe=5,towers=1"]
    assert settings[1][1] == preset("libero")  # old labels keep their TTFConfig
    assert isinstance(settings[3][1], InferenceSetting) and settings[3][1].ttf.keyframe == 4
    assert settings[4][1].reuse_towers
    with pytest.raises(ValueError, match="fusion_rate"):
        parse_ttf_list("off,vla-cache+ttf:rate=3")


def test_parse_ttf_refuses_settings_instead_of_dropping_their_reuse():
    with pytest.raises(ValueError, match="inference setting .* not a TTF preset"):
        parse_ttf("ttf-kqv")
    with pytest.raises(ValueError, match="unknown TTF preset 'nope'"):
        parse_ttf("nope")


def test_to_dict_names_the_setting():
    d = parse_setting("vla-cache+ttf:rate=0.5").to_dict()
    assert d["setting"] == "vla-cache+ttf" and d["keyframe"] == 3 and d["vla_cache"]["fusion_rate"] == 0.5
    assert parse_setting("vla-cache").to_dict()["vla_cache"]["reuse_layers"] == [2, 6, 9, 11]
    assert parse_setting("ttf-kqv").to_dict()["kv_reuse"] is True


def test_a_checkpoint_layer_fills_in_labels_that_leave_it_out():
    from ttf_vla.reuse import with_default_layer

    assert with_default_layer("libero", 1) == "libero:attention_layer=1"
    assert with_default_layer("libero:K=5", 1) == "libero:K=5,attention_layer=1"
    assert with_default_layer("attention-only", None) == "attention-only"  # the 7B model: presets unchanged
    for stated in ("libero:layer=2", "libero:attention_layer=2", "vla-cache:layer=0"):
        assert with_default_layer(stated, 1) == stated
    assert with_default_layer("off", 1) == "off"
    assert parse_setting(with_default_layer("ttf-kqv:towers=1", 1)).ttf.attention_layer == 1
    assert parse_setting(with_default_layer("vla-cache+ttf", 1)).vla_cache.attention_layer == 1


def test_a_checkpoints_reuse_layers_fill_in_vla_cache_labels_that_leave_them_out():
    from ttf_vla.reuse import with_default_layer

    assert with_default_layer("vla-cache", 1, (1,)) == "vla-cache:attention_layer=1,reuse_layers=1"
    assert parse_setting(with_default_layer("vla-cache+ttf:rate=0.5", 1, (1, 2))).vla_cache.reuse_layers == (1, 2)
    assert with_default_layer("vla-cache:layers=2", 1, (1,)) == "vla-cache:layers=2,attention_layer=1"  # stated: kept
    assert with_default_layer("libero", 1, (1,)) == "libero:attention_layer=1"  # no VLA-Cache: no reuse layers
    assert with_default_layer("vla-cache", None, None) == "vla-cache"


def test_settings_are_checked_against_the_model_config_alone(tiny_checkpoint):
    from ttf_vla.policy import setting_for

    import dataclasses

    config = tiny_checkpoint.model.config
    shallow = config.replace(text=dataclasses.replace(config.text, num_hidden_layers=3), ttf_attention_layer=1)
    with pytest.raises(ValueError, match="VLA-Cache reuse_layers has layer 6 but this decoder has 3 layers.*ttf_vla_reuse_layers"):
        setting_for("vla-cache", shallow)
    stated = shallow.replace(vla_cache_reuse_layers=(1,))
    assert setting_for("vla-cache", stated).vla_cache.reuse_layers == (1,)
    assert setting_for("libero", stated).ttf.attention_layer == 1
    with pytest.raises(ValueError, match="attention_layer=5 but this decoder has 3 layers"):
        setting_for("libero:layer=5", stated)
