"""Small random OpenVLA models in the real checkpoint layout, built offline in seconds.

The towers are the real timm model ids with size overrides, so every tensor name is the real
checkpoint's; the vocabulary keeps 32064 rows so action-token arithmetic is real.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .checkpoint import Checkpoint, save_checkpoint
from .config import OpenVLAConfig
from .llama import LlamaConfig
from .model import OpenVLA
from .processor import ImageProcessor
from .tiny_tokenizer import tiny_prompt_tokenizer


def _tower(width: int, depth: int, heads: int) -> dict:
    return {"embed_dim": width, "depth": depth, "num_heads": heads}


# tiny keeps 32 decoder layers so the presets' layer 15 exists, as in the 7B model.
SIZES = {
    "tiny": dict(towers=(_tower(32, 2, 2), _tower(48, 2, 2)), hidden=64, intermediate=128, layers=32, heads=4),
    # The shipped LIBERO policy (see ttf_vla/assets): sized so demos + training fit ~2 h of a 2-core CPU.
    "libero-small": dict(towers=(_tower(96, 3, 3), _tower(96, 3, 3)), hidden=192, intermediate=512, layers=3, heads=6),
    # libero-small with towers twice as wide, so that `train --init` can widen a libero-small checkpoint
    # (training.widen): twice the heads, and SigLIP's MLP exactly twice libero-small's 358 units.
    "libero-wide": dict(towers=(_tower(192, 3, 6), dict(_tower(192, 3, 6), mlp_ratio=716.5 / 192)),
                        hidden=192, intermediate=512, layers=3, heads=6),
    "mid": dict(towers=(_tower(384, 12, 6), _tower(384, 12, 6)), hidden=768, intermediate=2048, layers=12, heads=12),
}


def small_config(size: str = "tiny", **llama_changes) -> OpenVLAConfig:
    if size not in SIZES:
        raise ValueError(f"unknown model size {size!r}; accepted: {', '.join(SIZES)}")
    s = SIZES[size]
    text = LlamaConfig(
        vocab_size=32064,
        hidden_size=s["hidden"],
        intermediate_size=s["intermediate"],
        num_hidden_layers=s["layers"],
        num_attention_heads=s["heads"],
        num_key_value_heads=s["heads"],
        rms_norm_eps=1e-6,
        **llama_changes,
    )
    return OpenVLAConfig(tower_overrides=s["towers"], text=text, norm_stats=example_norm_stats())


def example_norm_stats() -> dict:
    """Plausible LIBERO-like statistics under the four fine-tunes' keys (so `unnorm_key` must be chosen)."""

    def stats(scale: float) -> dict:
        q = [0.9375 * scale, 0.8575 * scale, 0.9375 * scale, 0.1125, 0.1821, 0.3557, 1.0]
        return {
            "action": {
                "mean": [0.0] * 6 + [0.5],
                "std": [s / 2 for s in q[:6]] + [0.5],
                "max": q,
                "min": [-v for v in q[:6]] + [0.0],
                "q01": [-v for v in q[:6]] + [0.0],
                "q99": q,
                "mask": [True] * 6 + [False],
            },
            "num_transitions": 1000,
            "num_trajectories": 10,
        }

    scales = {"libero_spatial": 0.8, "libero_object": 1.0, "libero_goal": 0.9, "libero_10": 1.0}
    return {f"{suite}_no_noops": stats(scale) for suite, scale in scales.items()}


def build_model(config: OpenVLAConfig, seed: int = 0) -> OpenVLA:
    """Random weights, deterministic for a seed. Larger-than-default init spreads the logits."""
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        model = OpenVLA(config)
        for name, param in model.language_model.named_parameters():
            if name.endswith("proj.weight") or name.endswith("lm_head.weight") or "embed_tokens" in name:
                torch.nn.init.normal_(param, std=0.05)
    finally:
        torch.random.set_rng_state(generator_state)
    return model.eval()


def make_checkpoint(path: str | Path, size: str = "tiny", seed: int = 0, max_shard_bytes: int = 4 * 1024**2) -> Path:
    """Write a random model of `size` in the real layout (small shards, so sharding is exercised)."""
    config = small_config(size)
    model = build_model(config, seed)
    save_checkpoint(model, path, tiny_prompt_tokenizer(), ImageProcessor(), config.norm_stats, max_shard_bytes=max_shard_bytes)
    return Path(path)


def random_checkpoint(size: str = "tiny", seed: int = 0, dtype: torch.dtype = torch.float32) -> Checkpoint:
    """An in-memory checkpoint of `size` (no files), for benchmarks."""
    config = small_config(size)
    model = build_model(config, seed).to(dtype).requires_grad_(False)
    return Checkpoint(model, ImageProcessor(), tiny_prompt_tokenizer(), config.norm_stats, path=None)
