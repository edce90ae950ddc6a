"""The `--ttf` label grammar: every setting, its overrides, lists of labels, and the checkpoint's defaults."""

import pytest

from ttf_vla.fusion import preset
from ttf_vla.reuse import InferenceSetting, VLACacheConfig
from ttf_vla.settings import parse_setting, parse_setting_list, parse_ttf, with_checkpoint_defaults


def test_parse_specs():
    assert parse_ttf("off") is None
    assert parse_ttf("libero") == preset("libero")
    config = parse_ttf("libero:keyframe=5,topk=100")
    assert (config.keyframe, config.topk, config.tau) == (5, 100, 0.03)
    assert parse_ttf("pixel-only:K=7,tau=0.05").keyframe == 7
    assert parse_ttf("libero:attention=action").attention_source == "action"
    assert parse_ttf("libero:max_text_rows=none").max_text_rows is None
    with pytest.raises(ValueError, match="unknown TTF preset 'nope'"):
        parse_ttf("nope")
    with pytest.raises(ValueError, match="bad TTF override"):
        parse_ttf("libero:speed=9")
    with pytest.raises(ValueError, match="expected an integer"):
        parse_ttf("libero:keyframe=x")
    with pytest.raises(ValueError, match="keyframe"):
        parse_ttf("libero:keyframe=0")


def test_parse_list_keeps_overrides_with_their_preset():
    settings = parse_setting_list("off,libero,libero:keyframe=5,topk=100,pixel-only")
    assert [label for label, _ in settings] == ["off", "libero", "libero:keyframe=5,topk=100", "pixel-only"]
    assert settings[2][1].ttf.topk == 100 and settings[0][1].kind == "off"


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
    assert (goal.vla_cache.fused_share, goal.ttf.topk, goal.ttf.keyframe, goal.ttf.attention_layer) == (0.5, 128, 5, 6)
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
        ("vla-cache+ttf:rate=2", "fused_share"),
    ],
)


def test_bad_settings_fail_clearly(label, message):
    with pytest.raises(ValueError, match=message):
        parse_setting(label)


def test_parse_setting_list_accepts_the_new_labels_with_overrides():
    settings = parse_setting_list("off,libero,vla-cache,vla-cache+ttf:rate=0.5,K=4,ttf-kqv:keyframe=5,towers=1")
    labels = [label for label, _ in settings]
    assert labels == ["off", "libero", "vla-cache", "vla-cache+ttf:rate=0.5,K=4", "ttf-kqv:keyframe=5,towers=1"]
    assert settings[1][1].ttf == preset("libero") and settings[1][1].kind == "ttf"
    assert isinstance(settings[3][1], InferenceSetting) and settings[3][1].ttf.keyframe == 4
    assert settings[4][1].reuse_towers
    with pytest.raises(ValueError, match="fused_share"):
        parse_setting_list("off,vla-cache+ttf:rate=3")


def test_parse_ttf_refuses_settings_instead_of_dropping_their_reuse():
    with pytest.raises(ValueError, match="inference setting .* not a TTF preset"):
        parse_ttf("ttf-kqv")
    with pytest.raises(ValueError, match="unknown TTF preset 'nope'"):
        parse_ttf("nope")


def test_to_dict_names_the_setting():
    assert parse_setting("vla-cache+ttf:fusion_rate=0.5") == parse_setting("vla-cache+ttf:rate=0.5")  # its old name
    d = parse_setting("vla-cache+ttf:rate=0.5").to_dict()
    assert d["setting"] == "vla-cache+ttf" and d["keyframe"] == 3 and d["vla_cache"]["fused_share"] == 0.5
    assert parse_setting("vla-cache").to_dict()["vla_cache"]["reuse_layers"] == [2, 6, 9, 11]
    assert parse_setting("ttf-kqv").to_dict()["kv_reuse"] is True


def test_a_checkpoint_layer_fills_in_labels_that_leave_it_out():
    assert with_checkpoint_defaults("libero", 1) == "libero:attention_layer=1"
    assert with_checkpoint_defaults("libero:K=5", 1) == "libero:K=5,attention_layer=1"
    assert with_checkpoint_defaults("attention-only", None) == "attention-only"  # the 7B model: presets unchanged
    for stated in ("libero:layer=2", "libero:attention_layer=2", "vla-cache:layer=0"):
        assert with_checkpoint_defaults(stated, 1) == stated
    assert with_checkpoint_defaults("off", 1) == "off"
    assert parse_setting(with_checkpoint_defaults("ttf-kqv:towers=1", 1)).ttf.attention_layer == 1
    assert parse_setting(with_checkpoint_defaults("vla-cache+ttf", 1)).vla_cache.attention_layer == 1


def test_a_checkpoints_reuse_layers_fill_in_vla_cache_labels_that_leave_them_out():
    assert with_checkpoint_defaults("vla-cache", 1, (1,)) == "vla-cache:attention_layer=1,reuse_layers=1"
    assert parse_setting(with_checkpoint_defaults("vla-cache+ttf:rate=0.5", 1, (1, 2))).vla_cache.reuse_layers == (1, 2)
    assert with_checkpoint_defaults("vla-cache:layers=2", 1, (1,)) == "vla-cache:layers=2,attention_layer=1"  # stated: kept
    assert with_checkpoint_defaults("libero", 1, (1,)) == "libero:attention_layer=1"  # no VLA-Cache: no reuse layers
    assert with_checkpoint_defaults("vla-cache", None, None) == "vla-cache"
