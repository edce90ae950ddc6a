"""OpenVLA-OFT's settings: the VLA's own config.json, and the LIBERO constants the reference hard-codes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..openvla.config import OpenVLAConfig


@dataclass(frozen=True)
class OFTConfig:
    """The merged VLA's architecture (`config.json`, OpenVLA's layout without OFT flags) and OFT's LIBERO
    constants (`prismatic/vla/constants.py`): 8-step chunks of 7-d actions, 8-d proprio, two cameras
    (agentview, then the wrist), a 2-block MLPResNet head."""

    vla: OpenVLAConfig
    num_images: int = 2
    chunk: int = 8
    action_dim: int = 7
    proprio_dim: int = 8
    head_blocks: int = 2

    def __post_init__(self) -> None:
        for name in ("num_images", "chunk", "action_dim", "proprio_dim", "head_blocks"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"OFTConfig.{name} must be a positive int, got {value!r}")

    @property
    def patches_per_image(self) -> int:
        return self.vla.num_patches

    @property
    def num_vision_tokens(self) -> int:
        """Image patches of every camera (the proprio token comes after them)."""
        return self.num_images * self.vla.num_patches

    @property
    def num_action_positions(self) -> int:
        return self.chunk * self.action_dim

    def replace(self, **changes) -> "OFTConfig":
        return dataclasses.replace(self, **changes)
