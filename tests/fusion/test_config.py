import pytest

from ttf_vla.fusion import PRESETS, TTFConfig, parse_ttf, parse_ttf_list, preset


def test_presets_hold_the_paper_values():
    libero = preset("libero")
    assert (libero.mode, libero.keyframe, libero.topk, libero.tau) == ("hybrid", 3, 70, 0.03)
    assert (libero.attention_source, libero.attention_layer, libero.pixel_space) == ("text", 15, "normalized")
    robot = preset("real-robot")
    assert (robot.tau, robot.topk, robot.keyframe) == (0.01, 100, 3)
    assert preset("pixel-only").mode == "pixel" and preset("attention-only").mode == "attention"
    assert preset("paper-literal").pixel_space == "rgb"
    assert set(PRESETS) == {"libero", "real-robot", "pixel-only", "attention-only", "paper-literal"}


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(keyframe=0), "keyframe"),
        (dict(topk=257), "topk"),
        (dict(topk=-1), "topk"),
        (dict(mode="attention_guided"), "mode 'attention_guided' is unknown; accepted: hybrid, pixel, attention"),
        (dict(attention_source="vision"), "attention_source"),
        (dict(pixel_space="hsv"), "pixel_space"),
        (dict(tau=-0.1), "tau"),
        (dict(max_text_rows=0), "max_text_rows"),
        (dict(keyframe=2.5), "keyframe"),
    ],
)
def test_invalid_values_raise_at_construction(changes, message):
    with pytest.raises(ValueError, match=message):
        TTFConfig(**changes)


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
    settings = parse_ttf_list("off,libero,libero:keyframe=5,topk=100,pixel-only")
    assert [label for label, _ in settings] == ["off", "libero", "libero:keyframe=5,topk=100", "pixel-only"]
    assert settings[2][1].topk == 100 and settings[0][1] is None
