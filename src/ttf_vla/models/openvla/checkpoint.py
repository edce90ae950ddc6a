"""Load and save OpenVLA checkpoint directories in the real Hugging Face layout, without transformers.

Layout: config.json, model-0000N-of-0000M.safetensors + model.safetensors.index.json (or a single
model.safetensors), tokenizer.json (+ tokenizer_config.json), preprocessor_config.json,
dataset_statistics.json.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import OpenVLAConfig
from .model import OpenVLA
from .processor import ImageProcessor
from .tokenizer import PromptTokenizer

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
STATS_FILE = "dataset_statistics.json"
REQUIRED_FILES = ("config.json", "tokenizer.json", "preprocessor_config.json")
OFT_HEAD_PATTERN = "action_head--*_checkpoint.pt"  # beside the VLA: an OpenVLA-OFT checkpoint (models.oft)

# timm names DINOv2's LayerScale parameter `gamma`; the checkpoint stores it as `scale_factor`.
_TIMM_LAYERSCALE = re.compile(r"\.(ls[12])\.gamma$")
_CKPT_LAYERSCALE = re.compile(r"\.(ls[12])\.scale_factor$")


def to_checkpoint_key(name: str) -> str:
    return _TIMM_LAYERSCALE.sub(r".\1.scale_factor", name)


def to_module_key(name: str) -> str:
    return _CKPT_LAYERSCALE.sub(r".\1.gamma", name)


class CheckpointError(ValueError):
    """A checkpoint directory that is incomplete or does not match the architecture."""


@dataclass
class Checkpoint:
    """Everything a policy needs from a checkpoint directory."""

    model: OpenVLA
    processor: ImageProcessor
    tokenizer: PromptTokenizer
    norm_stats: dict
    path: Path | None  # None for an in-memory model


def inspect_checkpoint(path: str | Path, oft_vla: bool = False) -> OpenVLAConfig:
    """Check a checkpoint directory completely (files, tensor names, shapes) without loading any weights.

    Returns its config, with the action statistics filled in. Cheap even for the 7B model, so a long
    evaluation can fail before its first episode rather than in a worker. An OpenVLA-OFT directory is
    refused (its VLA read alone would decode action tokens it was never trained to emit) unless
    `oft_vla`, which `models.oft` passes to read the VLA part.
    """
    path = Path(path)
    config, expected, shard_of = _open(path, oft_vla)
    for shard in sorted(set(shard_of.values())):
        with safe_open(str(path / shard), framework="pt") as f:
            stored = set(f.keys())
            _check_shard(shard, shard_of, stored)
            for key in stored:
                if shard_of.get(key) == shard:
                    _check_shape(key, tuple(f.get_slice(key).get_shape()), expected, shard)
    return config


def load_checkpoint(path: str | Path, dtype: torch.dtype = torch.bfloat16, device: str | torch.device = "cpu",
                    oft_vla: bool = False) -> Checkpoint:
    """The OpenVLA model, processor, tokenizer and statistics of a directory (OFT refused as in `inspect_checkpoint`)."""
    path = Path(path)
    config, expected, shard_of = _open(path, oft_vla)
    with torch.device("meta"):
        model = OpenVLA(config)
    state = {}
    for shard in sorted(set(shard_of.values())):
        with safe_open(str(path / shard), framework="pt", device=str(device)) as f:
            stored = set(f.keys())
            _check_shard(shard, shard_of, stored)
            for key in stored:
                if shard_of.get(key) != shard:
                    continue  # the index is authoritative for which shard holds a tensor
                tensor = f.get_tensor(key)
                _check_shape(key, tuple(tensor.shape), expected, shard)
                state[to_module_key(key)] = tensor.to(dtype) if tensor.is_floating_point() else tensor
    model.load_state_dict(state, strict=True, assign=True)
    model.eval().requires_grad_(False)
    return Checkpoint(model, ImageProcessor.from_dir(path), PromptTokenizer.from_dir(path), config.norm_stats, path)


def _open(path: Path, oft_vla: bool) -> tuple[OpenVLAConfig, dict[str, tuple], dict[str, str]]:
    """Config, the architecture's expected {checkpoint key: shape}, and the checkpoint's {key: shard}."""
    if not path.is_dir():
        raise CheckpointError(f"checkpoint directory {path} does not exist")
    if not oft_vla and any(path.glob(OFT_HEAD_PATTERN)):
        raise CheckpointError(f"{path} is an OpenVLA-OFT checkpoint (it has {OFT_HEAD_PATTERN}): load it with "
                              f"ttf_vla.models.oft.load_oft_checkpoint (ttf-vla act, serve, eval libero and train --arch oft "
                              f"--init take it; this one runs OpenVLA checkpoints only)")
    missing = [name for name in REQUIRED_FILES if not (path / name).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint {path} is missing {', '.join(missing)}")
    config = OpenVLAConfig.from_hf_dict(json.loads((path / "config.json").read_text()))
    config = config.replace(norm_stats=_read_norm_stats(path, config))
    with torch.device("meta"):
        expected = {to_checkpoint_key(k): tuple(v.shape) for k, v in OpenVLA(config).state_dict().items()}
    shard_of = _weight_map(path)
    _check_keys(path, set(expected), set(shard_of))
    return config, expected, shard_of


def _check_shard(shard: str, shard_of: dict[str, str], stored: set[str]) -> None:
    absent = sorted(k for k, s in shard_of.items() if s == shard and k not in stored)
    if absent:
        raise CheckpointError(f"shard {shard} lacks {len(absent)} tensors its index lists, e.g. {absent[:3]}")


def _check_shape(key: str, shape: tuple, expected: dict[str, tuple], shard: str) -> None:
    if shape != expected[key]:
        raise CheckpointError(f"tensor {key} has shape {shape} in {shard}, the architecture expects {expected[key]}")


def save_checkpoint(
    model: OpenVLA,
    path: str | Path,
    tokenizer: PromptTokenizer,
    processor: ImageProcessor,
    norm_stats: dict,
    max_shard_bytes: int = 2 * 1024**3,
) -> None:
    """Write the real layout: sharded safetensors + index, configs, tokenizer, statistics."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {to_checkpoint_key(k): v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for key, tensor in state.items():
        nbytes = tensor.numel() * tensor.element_size()
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][key] = tensor
        size += nbytes
    weight_map = {}
    for i, shard in enumerate(shards, start=1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file(shard, str(path / name), metadata={"format": "pt"})
        weight_map.update({key: name for key in shard})
    total = sum(t.numel() * t.element_size() for t in state.values())
    _write_json(path / INDEX_FILE, {"metadata": {"total_size": total}, "weight_map": weight_map})
    _write_json(path / "config.json", model.config.replace(norm_stats=norm_stats).to_hf_dict())
    _write_json(path / STATS_FILE, norm_stats)
    tokenizer.save(path)
    processor.save(path)


def _read_norm_stats(path: Path, config: OpenVLAConfig) -> dict:
    if (path / STATS_FILE).is_file():
        return json.loads((path / STATS_FILE).read_text())
    if config.norm_stats:
        return config.norm_stats
    raise CheckpointError(f"checkpoint {path} has no {STATS_FILE} and no norm_stats in config.json")


def _weight_map(path: Path) -> dict[str, str]:
    if (path / INDEX_FILE).is_file():
        weight_map = json.loads((path / INDEX_FILE).read_text()).get("weight_map")
        if not weight_map:
            raise CheckpointError(f"{path / INDEX_FILE} has no weight_map")
        absent = sorted({s for s in weight_map.values() if not (path / s).is_file()})
        if absent:
            raise CheckpointError(f"checkpoint {path} is missing shard file(s) {', '.join(absent)} listed in {INDEX_FILE}")
        return weight_map
    if (path / SINGLE_FILE).is_file():
        with safe_open(str(path / SINGLE_FILE), framework="pt") as f:
            return {key: SINGLE_FILE for key in f.keys()}
    raise CheckpointError(f"checkpoint {path} has neither {INDEX_FILE} nor {SINGLE_FILE}")


def _check_keys(path: Path, expected: set[str], stored: set[str]) -> None:
    missing, unexpected = sorted(expected - stored), sorted(stored - expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} tensors missing (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensors (e.g. {', '.join(unexpected[:3])})")
        raise CheckpointError(f"checkpoint {path} does not match the OpenVLA architecture in its config.json: {'; '.join(parts)}")


def _write_json(file: Path, data) -> None:
    file.write_text(json.dumps(data, indent=2))
