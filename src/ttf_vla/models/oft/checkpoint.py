"""OpenVLA-OFT checkpoint directories: the merged VLA in OpenVLA's layout, plus two torch state dicts.

    config.json, model-*.safetensors (+ index), tokenizer and processor files    (models.openvla.checkpoint)
    dataset_statistics.json                   with `proprio` q01/q99 beside `action`, per dataset
    action_head--{step}_checkpoint.pt         L1RegressionActionHead, saved from DDP (keys start `module.`)
    proprio_projector--{step}_checkpoint.pt   ProprioProjector, the same way

The .pt files are read with `torch.load(weights_only=True)`: tensors only, no pickled code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ..openvla.checkpoint import OFT_HEAD_PATTERN, CheckpointError, inspect_checkpoint, load_checkpoint, save_checkpoint
from ..openvla.processor import ImageProcessor
from ..openvla.tokenizer import PromptTokenizer
from .config import OFTConfig
from .model import OpenVLAOFT

MODULE_FILES = ("action_head", "proprio_projector")
DDP_PREFIX = "module."


@dataclass
class OFTCheckpoint:
    """Everything an OFT policy needs from a checkpoint directory."""

    model: OpenVLAOFT
    processor: ImageProcessor
    tokenizer: PromptTokenizer
    norm_stats: dict
    path: Path | None  # None for an in-memory model


def is_oft_checkpoint(path: str | Path) -> bool:
    """An OFT checkpoint is an OpenVLA directory with an `action_head--*_checkpoint.pt` beside it."""
    return any(Path(path).glob(OFT_HEAD_PATTERN))


def module_file(path: Path, name: str) -> Path:
    """The one `{name}--{step}_checkpoint.pt` of the directory (the reference refuses several, as we do)."""
    found = sorted(path.glob(f"{name}--*_checkpoint.pt"))
    if len(found) != 1:
        listed = ", ".join(f.name for f in found) or "none"
        raise CheckpointError(f"OFT checkpoint {path} needs exactly one {name}--{{step}}_checkpoint.pt, found {listed}")
    return found[0]


def inspect_oft_checkpoint(path: str | Path) -> OFTConfig:
    """Check an OFT directory completely (VLA shards, both .pt files' names and shapes, the proprio
    statistics) without keeping any weights; returns its config."""
    path = Path(path)
    config = OFTConfig(vla=inspect_checkpoint(path, oft_vla=True))
    check_proprio_stats(path, config)
    with torch.device("meta"):
        model = OpenVLAOFT(config)
    for name in MODULE_FILES:
        _read_module_state(path, name, getattr(model, name), mmap=True)
    return config


def load_oft_checkpoint(path: str | Path, dtype: torch.dtype = torch.bfloat16, device: str | torch.device = "cpu") -> OFTCheckpoint:
    path = Path(path)
    vla = load_checkpoint(path, dtype=dtype, device=device, oft_vla=True)
    config = OFTConfig(vla=vla.model.config)
    check_proprio_stats(path, config)
    with torch.device("meta"):
        model = OpenVLAOFT(config)
    model.vla = vla.model
    for name in MODULE_FILES:
        module = getattr(model, name)
        state = _read_module_state(path, name, module, mmap=False)
        module.load_state_dict({k: v.to(device=device, dtype=dtype) for k, v in state.items()}, strict=True, assign=True)
    model.eval().requires_grad_(False)
    return OFTCheckpoint(model, vla.processor, vla.tokenizer, vla.norm_stats, path)


def save_oft_checkpoint(model: OpenVLAOFT, path: str | Path, tokenizer: PromptTokenizer, processor: ImageProcessor,
                        norm_stats: dict, step: int = 0, max_shard_bytes: int = 2 * 1024**3) -> None:
    """The reference's layout: OpenVLA's files for the VLA, DDP-prefixed state dicts for the two modules."""
    path = Path(path)
    save_checkpoint(model.vla, path, tokenizer, processor, norm_stats, max_shard_bytes=max_shard_bytes)
    for name in MODULE_FILES:
        state = {DDP_PREFIX + k: v.detach().contiguous().cpu() for k, v in getattr(model, name).state_dict().items()}
        torch.save(state, path / f"{name}--{step}_checkpoint.pt")


def check_proprio_stats(path: Path, config: OFTConfig) -> None:
    """Every dataset's statistics carry `proprio` q01/q99 of the proprio's size (the input is normalised with them)."""
    for key, stats in config.vla.norm_stats.items():
        proprio = stats.get("proprio") if isinstance(stats, dict) else None
        if not proprio or "q01" not in proprio or "q99" not in proprio:
            raise CheckpointError(f"OFT checkpoint {path}: the statistics of {key!r} have no proprio q01/q99 "
                                  f"(dataset_statistics.json needs them beside 'action' to normalise the proprio input)")
        sizes = {len(proprio["q01"]), len(proprio["q99"])}
        if sizes != {config.proprio_dim}:
            raise CheckpointError(f"OFT checkpoint {path}: the proprio statistics of {key!r} have {sorted(sizes)} values, "
                                  f"the model takes {config.proprio_dim}")


def _read_module_state(path: Path, name: str, module: nn.Module, mmap: bool) -> dict[str, torch.Tensor]:
    file = module_file(path, name)
    try:
        stored = torch.load(file, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as error:  # a truncated file, or one that pickles more than tensors
        raise CheckpointError(f"cannot read {file} as a state dict of tensors: {error}") from error
    if not isinstance(stored, dict):
        raise CheckpointError(f"{file} holds a {type(stored).__name__}, not a state dict")
    state = {(k[len(DDP_PREFIX):] if k.startswith(DDP_PREFIX) else k): v for k, v in stored.items()}
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        parts = [f"missing {', '.join(missing)}"] if missing else []
        parts += [f"unexpected {', '.join(unexpected)}"] if unexpected else []
        raise CheckpointError(f"{file} does not match OFT's {name}: {'; '.join(parts)}")
    for key, shape in expected.items():
        if tuple(state[key].shape) != shape:
            raise CheckpointError(f"tensor {key} has shape {tuple(state[key].shape)} in {file.name}, "
                                  f"OFT's {name} expects {shape}")
    return state
