"""The towers' block loop with K/V kept between steps, against timm."""

import torch

from ttf_vla.models.openvla.tower_reuse import tower_features_with_reuse
from ttf_vla.models.openvla.vision import tower_features


def test_tower_block_loop_is_timm_bit_for_bit(tiny_checkpoint):
    backbone = tiny_checkpoint.model.vision_backbone
    images = torch.randn(1, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        for tower in (backbone.featurizer, backbone.fused_featurizer):
            kv = []
            ours, rows = tower_features_with_reuse(tower, images, None, kv)
            assert torch.equal(ours, tower_features(tower, images))
            assert len(kv) == len(tower.blocks) - 1 and rows == 256 + tower.num_prefix_tokens
            # Reusing every patch's K/V unchanged (same image) recomputes the kept rows exactly.
            keep = torch.zeros(256, dtype=torch.bool)
            keep[::3] = True
            partial, rows = tower_features_with_reuse(tower, images, keep, kv)
            assert rows == int(keep.sum()) + tower.num_prefix_tokens
            torch.testing.assert_close(partial[:, keep], ours[:, keep], atol=1e-5, rtol=0)
            assert not partial[:, ~keep].any()
