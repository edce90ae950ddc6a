"""The policy's reading of a setting on a given model."""

import dataclasses

import pytest

from ttf_vla.policies import setting_for


def test_settings_are_checked_against_the_model_config_alone(tiny_checkpoint):
    config = tiny_checkpoint.model.config
    shallow = config.replace(text=dataclasses.replace(config.text, num_hidden_layers=3), ttf_attention_layer=1)
    with pytest.raises(ValueError, match="VLA-Cache reuse_layers has layer 6 but this decoder has 3 layers.*ttf_vla_reuse_layers"):
        setting_for("vla-cache", shallow)
    stated = shallow.replace(vla_cache_reuse_layers=(1,))
    assert setting_for("vla-cache", stated).vla_cache.reuse_layers == (1,)
    assert setting_for("libero", stated).ttf.attention_layer == 1
    with pytest.raises(ValueError, match="attention_layer=5 but this decoder has 3 layers"):
        setting_for("libero:layer=5", stated)


def test_the_setting_is_also_accepted_under_its_earlier_name_ttf(tiny_checkpoint):
    from ttf_vla.policies import OpenVLAPolicy

    assert OpenVLAPolicy(tiny_checkpoint, ttf="libero:K=5").setting == OpenVLAPolicy(tiny_checkpoint, "libero:K=5").setting
    with pytest.raises(TypeError, match="pass the setting once"):
        OpenVLAPolicy(tiny_checkpoint, "libero", ttf="off")
