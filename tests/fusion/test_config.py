import pytest

from ttf_vla.fusion import PRESETS, TTFConfig, preset


def test_presets_hold_the_paper_values():
    libero = preset("libero")
    assert (libero.mode, libero.keyframe, libero.topk, libero.tau) == ("hybrid", 3, 70, 0.03)
    assert (libero.attention_source, libero.attention_layer, libero.pixel_space) == ("text", 15, "normalized")
    robot = preset("real-robot")
    assert (robot.tau, robot.topk, robot.keyframe) == (0.01, 100, 3)
    assert preset("pixel-only").mode == "pixel" and preset("attention-only").mode == "attention"
    assert preset("paper-literal").pixel_space == "rgb"
    assert (libero.refresh, libero.pixel_floor) == ("keyframe", "none")  # the paper's rules unless asked
    assert preset("noise-aware") == libero.replace(pixel_floor="median")  # ours, not the paper's
    assert set(PRESETS) == {"libero", "real-robot", "pixel-only", "attention-only", "paper-literal", "noise-aware"}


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


def test_preset_names_what_exists():
    with pytest.raises(ValueError, match="unknown TTF preset 'nope'; accepted: libero, real-robot"):
        preset("nope")
