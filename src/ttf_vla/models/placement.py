"""Where a model runs: the --device / --dtype options shared by every command that loads a checkpoint."""

from __future__ import annotations

import argparse

DTYPE_NAMES = ("auto", "bf16", "fp32")


def add_placement_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    parser.add_argument("--dtype", default="auto", choices=DTYPE_NAMES, help="auto = bf16 on CUDA, fp32 on CPU")


def resolve_placement(device: str | None, dtype: str = "auto") -> tuple[str, "torch.dtype"]:  # noqa: F821
    import torch

    if dtype not in DTYPE_NAMES:
        raise ValueError(f"unknown dtype {dtype!r}; accepted: {', '.join(DTYPE_NAMES)}")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if dtype == "auto":
        dtype = "bf16" if str(device).startswith("cuda") else "fp32"
    return str(device), {"bf16": torch.bfloat16, "fp32": torch.float32}[dtype]
