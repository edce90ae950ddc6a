"""The identity of a checkpoint directory's weights, whichever family it holds (`policies.registry` tells the
family)."""

from __future__ import annotations

import hashlib
from pathlib import Path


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
