"""Which model family a checkpoint directory holds, and loading either: OpenVLA, or OpenVLA-OFT (an OpenVLA
directory with `action_head--*_checkpoint.pt` beside it)."""

from __future__ import annotations

from pathlib import Path

import torch

from .openvla import Checkpoint, OpenVLAConfig, inspect_checkpoint, load_checkpoint
from .oft import OFTCheckpoint, OFTConfig, inspect_oft_checkpoint, is_oft_checkpoint, load_oft_checkpoint


def inspect_any_checkpoint(path: str | Path) -> OpenVLAConfig | OFTConfig:
    """`inspect_checkpoint` or `inspect_oft_checkpoint`, as the directory is (no weights are kept)."""
    return inspect_oft_checkpoint(path) if is_oft_checkpoint(path) else inspect_checkpoint(path)


def load_any_checkpoint(path: str | Path, dtype: torch.dtype = torch.bfloat16,
                        device: str | torch.device = "cpu") -> Checkpoint | OFTCheckpoint:
    load = load_oft_checkpoint if is_oft_checkpoint(path) else load_checkpoint
    return load(path, dtype=dtype, device=device)


def norm_stats_of(config: OpenVLAConfig | OFTConfig) -> dict:
    """The action (and, for OFT, proprio) statistics an inspected config carries."""
    return config.vla.norm_stats if isinstance(config, OFTConfig) else config.norm_stats
