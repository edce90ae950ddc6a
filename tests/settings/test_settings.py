"""The `--ttf` label grammar: every setting, its overrides, lists of labels, and the checkpoint's defaults."""

import dataclasses

import pytest

from ttf_vla.fusion import preset
from ttf_vla.reuse import VLACacheConfig
from ttf_vla.settings import InferenceSetting, parse_setting, parse_setting_list, parse_ttf, with_checkpoint_defaults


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


def _label_with_defaults(label: str, layer, reuse_layers=None) -> str:
    """The reference: the label rewritten with the checkpoint's values appended, as the grammar reads them."""
    overrides = label.partition(":")[2]
    named = {k.strip() for k in (item.partition("=")[0] for item in overrides.split(",")) if k.strip()}
    named = {{"K": "keyframe", "k": "topk", "layer": "attention_layer", "layers": "reuse_layers"}.get(k, k) for k in named}
    added = [f"attention_layer={layer}"] if label != "off" and layer is not None and "attention_layer" not in named else []
    if label.partition(":")[0] in ("vla-cache", "vla-cache+ttf") and reuse_layers is not None and "reuse_layers" not in named:
        added.append("reuse_layers=" + "/".join(map(str, reuse_layers)))
    return label + ("," if overrides else ":") + ",".join(added) if added else label


LABELS = ["off", "libero", "libero:K=5", "attention-only", "libero:layer=2", "libero:attention_layer=2", "real-robot:k=20",
          "ttf-kqv", "ttf-kqv:towers=1", "ttf-kqv:layer=3,K=2", "vla-cache", "vla-cache:layer=0", "vla-cache:layers=2",
          "vla-cache+ttf", "vla-cache+ttf:rate=0.5", "vla-cache+ttf:K=2,refresh=rolling", "vla-cache+ttf:layer=1,layers=1/2"]


@pytest.mark.parametrize("label", LABELS)
@pytest.mark.parametrize("layer, reuse_layers", [(1, (1,)), (2, (0, 2)), (None, None), (1, None)])
def test_checkpoint_defaults_go_on_the_object_as_on_the_label(label, layer, reuse_layers):
    """One parse: the defaults applied to the parsed object equal those of the label rewritten and parsed."""
    applied = with_checkpoint_defaults(parse_setting(label), layer, reuse_layers)
    assert applied == parse_setting(_label_with_defaults(label, layer, reuse_layers))
    assert applied.to_dict() == parse_setting(_label_with_defaults(label, layer, reuse_layers)).to_dict()
    assert applied.label == label  # the label stays the user's


def test_a_checkpoint_layer_fills_in_only_what_a_label_leaves_out():
    assert with_checkpoint_defaults("libero", 1).ttf.attention_layer == 1
    assert with_checkpoint_defaults("libero:layer=2", 1).ttf.attention_layer == 2  # stated: kept
    assert with_checkpoint_defaults("vla-cache:layers=2", 1, (1,)).vla_cache.reuse_layers == (2,)
    assert with_checkpoint_defaults("vla-cache+ttf", 1).ttf.attention_layer == 1  # TTF's follows VLA-Cache's layer
    assert with_checkpoint_defaults("attention-only", None) == parse_setting("attention-only")  # the 7B model: unchanged
    built = InferenceSetting(ttf=parse_ttf("libero"))  # built by hand: taken as it is
    assert with_checkpoint_defaults(built, 1).ttf.attention_layer == 15
    # The negative control: without what the label named, the defaults would overwrite a stated layer.
    forgetful = dataclasses.replace(parse_setting("libero:layer=2"), explicit=frozenset())
    assert with_checkpoint_defaults(forgetful, 1).ttf.attention_layer == 1


def test_a_label_is_read_once_at_the_edge(monkeypatch, tmp_path, capsys, tiny_checkpoint_dir, moving_frames):
    """`act` reads its --ttf label once, and the policy takes the object: the checkpoint's defaults go on it."""
    import numpy as np

    from ttf_vla import settings
    from ttf_vla.cli import main

    reads = []
    real = settings._parse_label
    monkeypatch.setattr(settings, "_parse_label", lambda label: reads.append(label) or real(label))
    np.save(tmp_path / "frames.npy", moving_frames[:2])
    assert main(["act", "--checkpoint", str(tiny_checkpoint_dir), "--frames", str(tmp_path / "frames.npy"), "--instruction",
                 "pick up the milk", "--unnorm-key", "libero_object_no_noops", "--ttf", "vla-cache+ttf:K=2", "--json"]) == 0
    capsys.readouterr()
    assert reads == ["vla-cache+ttf:K=2"]
