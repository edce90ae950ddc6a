"""Which model family a checkpoint directory holds, and loading either: OpenVLA, or OpenVLA-OFT (an OpenVLA
directory with `action_head--*_checkpoint.pt` beside it)."""

from __future__ import annotations

import hashlib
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


# A fingerprint reads this many blocks of each weight file, spread over it: a fine-tune changes every tensor,
# so every block, and 1 MiB per file keeps it instant on a 15 GB checkpoint.
FINGERPRINT_BLOCKS = 16
FINGERPRINT_BLOCK_BYTES = 1 << 16


def weights_fingerprint(path: str | Path) -> str:
    """An identity of a checkpoint directory's weights (its `.safetensors` and `.pt` files: names, sizes and
    sampled bytes), so a results folder can tell a new model shipped under the same path from the old one."""
    files = sorted(p for p in Path(path).iterdir() if p.suffix in (".safetensors", ".pt"))
    if not files:
        raise FileNotFoundError(f"{path} holds no weight files (*.safetensors, *.pt)")
    digest = hashlib.blake2b(digest_size=8)
    for file in files:
        size = file.stat().st_size
        digest.update(f"{file.name}:{size};".encode())
        with file.open("rb") as stream:
            for block in range(FINGERPRINT_BLOCKS):
                stream.seek(size * block // FINGERPRINT_BLOCKS)
                digest.update(stream.read(FINGERPRINT_BLOCK_BYTES))
    return digest.hexdigest()
