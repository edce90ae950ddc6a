"""Small random OpenVLA-OFT models in the reference's checkpoint layout, built offline in seconds."""

from __future__ import annotations

from pathlib import Path

import torch

from ..openvla.processor import ImageProcessor
from ..openvla.tiny import build_model, example_norm_stats, small_config
from ..openvla.tiny_tokenizer import tiny_prompt_tokenizer
from .checkpoint import OFTCheckpoint, save_oft_checkpoint
from .config import OFTConfig
from .model import OpenVLAOFT

# LIBERO-like proprio bounds: eef position (m), axis-angle (rad), the two gripper finger joints (m).
PROPRIO_Q01 = [-0.25, -0.30, 0.85, 2.60, -0.90, -0.40, 0.001, -0.040]
PROPRIO_Q99 = [0.20, 0.30, 1.30, 3.30, 0.70, 0.40, 0.040, -0.001]


def example_oft_norm_stats() -> dict:
    """The OpenVLA example statistics with OFT's `proprio` entry beside each dataset's `action`."""
    stats = example_norm_stats()
    for entry in stats.values():
        entry["proprio"] = {"q01": list(PROPRIO_Q01), "q99": list(PROPRIO_Q99), "mean": [0.0] * 8, "std": [1.0] * 8}
    return stats


def oft_config(size: str = "tiny") -> OFTConfig:
    return OFTConfig(vla=small_config(size).replace(norm_stats=example_oft_norm_stats()))


def build_oft_model(config: OFTConfig, seed: int = 0) -> OpenVLAOFT:
    """Random weights, deterministic for a seed: the VLA as `build_model`, the head and projector from seed + 1."""
    generator_state = torch.random.get_rng_state()
    try:
        with torch.device("meta"):
            model = OpenVLAOFT(config)
        model.vla = build_model(config.vla, seed)
        torch.manual_seed(seed + 1)
        model.action_head.to_empty(device="cpu").apply(_reset)
        model.proprio_projector.to_empty(device="cpu").apply(_reset)
    finally:
        torch.random.set_rng_state(generator_state)
    return model.eval()


def _reset(module: torch.nn.Module) -> None:
    if hasattr(module, "reset_parameters"):
        module.reset_parameters()


def make_oft_checkpoint(path: str | Path, size: str = "tiny", seed: int = 0, max_shard_bytes: int = 4 * 1024**2) -> Path:
    """Write a random OFT model of `size` in the reference's layout (small shards, so sharding is exercised)."""
    config = oft_config(size)
    model = build_oft_model(config, seed)
    save_oft_checkpoint(model, path, tiny_prompt_tokenizer(), ImageProcessor(), config.vla.norm_stats,
                        max_shard_bytes=max_shard_bytes)
    return Path(path)


def random_oft_checkpoint(size: str = "tiny", seed: int = 0, dtype: torch.dtype = torch.float32) -> OFTCheckpoint:
    """An in-memory OFT checkpoint of `size` (no files), for tests and benchmarks."""
    config = oft_config(size)
    model = build_oft_model(config, seed).to(dtype).requires_grad_(False)
    return OFTCheckpoint(model, ImageProcessor(), tiny_prompt_tokenizer(), config.vla.norm_stats, path=None)
