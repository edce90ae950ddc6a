"""The fused DINOv2 + SigLIP vision backbone (timm towers) and the projector into the LLM."""

from __future__ import annotations

import timm
import torch
from torch import nn

from .config import OpenVLAConfig

TOWERS = ("dino", "siglip")


def split_towers(pixel_values: torch.Tensor) -> dict[str, torch.Tensor]:
    """`pixel_values` [B, 6, H, W] -> each tower's own normalised input: DINOv2 channels 0-2, SigLIP 3-5."""
    if pixel_values.dim() != 4 or pixel_values.shape[1] != 6:
        raise ValueError(f"pixel_values must be [B, 6, H, W] (DINO + SigLIP channels), got {tuple(pixel_values.shape)}")
    return {"dino": pixel_values[:, :3], "siglip": pixel_values[:, 3:]}


def create_tower(model_id: str, image_size: int, overrides: dict) -> nn.Module:
    return timm.create_model(model_id, pretrained=False, num_classes=0, img_size=image_size, **overrides)


def tower_features(tower: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """Output of the second-to-last block, prefix tokens (CLS, registers) dropped, no final norm: [B, N, D].

    The same features as OpenVLA's `get_intermediate_layers(n={depth - 2})`, but `stop_early` skips the
    last block, whose output nobody reads.
    """
    (features,) = tower.forward_intermediates(
        images,
        indices=[len(tower.blocks) - 2],
        return_prefix_tokens=False,
        norm=False,
        output_fmt="NLC",
        intermediates_only=True,
        stop_early=True,
    )
    return features


class FusedVisionBackbone(nn.Module):
    """DINOv2 reads channels 0-2 of `pixel_values`, SigLIP channels 3-5 (each normalised its own way)."""

    def __init__(self, config: OpenVLAConfig):
        super().__init__()
        dino_id, siglip_id = config.timm_model_ids
        self.featurizer = create_tower(dino_id, config.image_size, config.tower_overrides[0])
        self.fused_featurizer = create_tower(siglip_id, config.image_size, config.tower_overrides[1])
        for name, tower in zip(TOWERS, (self.featurizer, self.fused_featurizer)):
            if len(tower.blocks) < 2:
                raise ValueError(f"{name} tower needs at least 2 blocks (features come from the second-to-last)")

    @property
    def embed_dims(self) -> dict[str, int]:
        return {"dino": self.featurizer.embed_dim, "siglip": self.fused_featurizer.embed_dim}

    @property
    def towers(self) -> dict[str, nn.Module]:
        return {"dino": self.featurizer, "siglip": self.fused_featurizer}

    def forward(self, pixel_values: torch.Tensor) -> dict[str, torch.Tensor]:
        inputs = split_towers(pixel_values)
        return {name: tower_features(tower, inputs[name]) for name, tower in self.towers.items()}


class Projector(nn.Module):
    """OpenVLA's fused GELU MLP: vision_dim -> 4 vision_dim -> llm_dim -> llm_dim."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act = nn.GELU()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act(self.fc2(self.act(self.fc1(features)))))
