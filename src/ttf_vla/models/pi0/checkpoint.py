"""pi0 checkpoint directories in LeRobot's saved layout, unchanged, read without LeRobot or transformers.

    config.json                          PI0Config's fields, "type": "pi0" (`config.Pi0Config.from_dict`)
    model.safetensors                    PI0Policy's state dict: keys `model.paligemma_with_expert...`, `model.state_proj...`
    policy_preprocessor.json             the input pipeline; its `normalizer_processor` step names its state file,
    policy_preprocessor_step_5_normalizer_processor.safetensors     `observation.state.mean` / `.std` (and the rest)
    policy_postprocessor.json            the output pipeline; its `unnormalizer_processor` step's state file,
    policy_postprocessor_step_0_unnormalizer_processor.safetensors  `action.mean` / `.std`
    tokenizer.json                       not LeRobot's: it loads PaliGemma's tokenizer by name from the Hub; put that
                                         file here (or pass tokenizer=) for an offline load

pi0.5 (config.json `"type": "pi05"`) has the same files: no `state_proj` nor `action_time_mlp_*` but `time_mlp_in/out`,
the expert's norms as `...layernorm.dense.weight/.bias` and `gemma_expert.model.norm.dense.*` (adaptive), the
normaliser after the batch step (`policy_preprocessor_step_2_normalizer_processor.safetensors`) and statistics
`observation.state.q01/.q99`, `action.q01/.q99` (QUANTILES); then `pi05_prepare_state_tokenizer_processor_step`.

openpi's converted PyTorch checkpoints (`PI0Pytorch` saved alone) have the same names without the leading
``model.``; both load. SigLIP runs as timm's ViT: `VISION_RULES` (the one mapping table) renames HF's SigLIP
tensors, fuses q/k/v into timm's qkv and reshapes the position embedding.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from tokenizers import Tokenizer

from ..openvla.checkpoint import CheckpointError
from .config import ACTION_KEY, STATE_KEY, TYPE, Pi0Config
from .model import SUFFIX_MODULES, Pi0
from .pi05 import QUANTILE_STATS, SUFFIX_MODULES_PI05
from .tokenizer import REAL_TOKENIZER, TOKENIZER_FILE, Pi0Tokenizer

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
NORMALIZER_STEP, UNNORMALIZER_STEP = "normalizer_processor", "unnormalizer_processor"
LEROBOT_PREFIX = "model."  # PI0Policy.model; openpi's PI0Pytorch saves without it
TOKENIZER_NOTE = ("LeRobot's processor loads PaliGemma's tokenizer ({real}) by name from the Hugging Face Hub; put "
                  "that repository's tokenizer.json in {path}, or pass tokenizer=PATH (a tokenizer.json)")
EPS = 1e-8  # LeRobot's normaliser: (x - mean) / (std + eps); out: x * std + mean

# Module prefix -> checkpoint prefix (names below the prefix are equal).
RENAMES = (
    ("language.", "paligemma_with_expert.paligemma.model.language_model."),
    ("expert.", "paligemma_with_expert.gemma_expert.model."),
    ("projector.", "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."),
    *((f"{name}.", f"{name}.") for name in dict.fromkeys(SUFFIX_MODULES + SUFFIX_MODULES_PI05)),
)
PI05_STEP = "pi05_prepare_state_tokenizer_processor_step"
# The tensors only one of the two variants has: a checkpoint holding the other's is named for what it is.
ONLY = {False: ("state_proj.", "action_time_mlp_in.", "action_time_mlp_out."), True: ("time_mlp_in.", "time_mlp_out.")}
VISION_MODULE, VISION_CHECKPOINT = "vision.", "paligemma_with_expert.paligemma.model.vision_tower.vision_model."
# timm's SigLIP name -> HF's (below the prefixes); qkv and pos_embed are handled beside (shapes change).
VISION_RULES = (
    (r"patch_embed\.proj\.(weight|bias)", r"embeddings.patch_embedding.\1"),
    (r"pos_embed", r"embeddings.position_embedding.weight"),
    (r"blocks\.(\d+)\.norm1\.(weight|bias)", r"encoder.layers.\1.layer_norm1.\2"),
    (r"blocks\.(\d+)\.norm2\.(weight|bias)", r"encoder.layers.\1.layer_norm2.\2"),
    (r"blocks\.(\d+)\.attn\.proj\.(weight|bias)", r"encoder.layers.\1.self_attn.out_proj.\2"),
    (r"blocks\.(\d+)\.mlp\.(fc1|fc2)\.(weight|bias)", r"encoder.layers.\1.mlp.\2.\3"),
    (r"norm\.(weight|bias)", r"post_layernorm.\1"),
)
QKV = re.compile(r"blocks\.(\d+)\.attn\.qkv\.(weight|bias)")
# In the checkpoint, read by nobody at inference: the two lm_heads (PaliGemma's is tied to embed_tokens).
UNUSED = ("paligemma_with_expert.paligemma.lm_head.weight", "paligemma_with_expert.gemma_expert.lm_head.weight")
TIED_EMBEDDING = ("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight", UNUSED[0])


@dataclass
class Pi0Checkpoint:
    """Everything a pi0 policy needs from a checkpoint directory."""

    model: Pi0
    tokenizer: Pi0Tokenizer
    stats: dict  # {"observation.state": {"mean", "std"}, "action": {...}} (pi0.5: "q01", "q99"): float64 numpy arrays
    path: Path | None  # None for an in-memory model
    eps: float = EPS


# ---------------------------------------------------------------------------------------------- the name table


def checkpoint_names(name: str) -> list[str]:
    """The checkpoint tensor(s) (without LeRobot's `model.` prefix) behind one module tensor: three for timm's fused
    qkv (HF's q, k, v in that order), one otherwise."""
    if name.startswith(VISION_MODULE):
        inner = name[len(VISION_MODULE):]
        match = QKV.fullmatch(inner)
        if match:
            layer, kind = match.groups()
            return [f"{VISION_CHECKPOINT}encoder.layers.{layer}.self_attn.{p}_proj.{kind}" for p in "qkv"]
        for pattern, replacement in VISION_RULES:
            if re.fullmatch(pattern, inner):
                return [VISION_CHECKPOINT + re.sub(pattern, replacement, inner)]
        raise KeyError(f"no checkpoint name for SigLIP tensor {inner}")
    for module, checkpoint in RENAMES:
        if name.startswith(module):
            return [checkpoint + name[len(module):]]
    raise KeyError(f"no checkpoint name for module tensor {name}")


def to_checkpoint(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Module state dict -> the checkpoint's tensors (without LeRobot's `model.` prefix)."""
    out = {}
    for name, tensor in state.items():
        names = checkpoint_names(name)
        if name == VISION_MODULE + "pos_embed":
            tensor = tensor[0]  # timm's [1, N, D]; HF's embedding table [N, D]
        out.update(zip(names, tensor.chunk(3, dim=0) if len(names) == 3 else [tensor]))
    return out


def from_checkpoint(read: Callable[[str], torch.Tensor], module_names: list[str]) -> dict[str, torch.Tensor]:
    """The module state dict, reading each checkpoint tensor by name (`read`, prefix already resolved)."""
    state = {}
    for name in module_names:
        parts = [read(key) for key in checkpoint_names(name)]
        tensor = torch.cat(parts) if len(parts) == 3 else parts[0]
        state[name] = tensor[None] if name == VISION_MODULE + "pos_embed" else tensor
    return state


# ---------------------------------------------------------------------------------------------- reading


def checkpoint_type(path: str | Path) -> str | None:
    """config.json's "type" of a directory, or None (no file, not JSON, not an object)."""
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        return None
    try:
        kind = json.loads(file.read_text()).get("type")
    except (ValueError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


def is_pi0_checkpoint(path: str | Path, types: tuple[str, ...] = (TYPE,)) -> bool:
    """A directory whose config.json says `"type": "pi0"` (LeRobot's PI0Config), or one of `types` (TYPES: pi0 or
    pi0.5, both of which this loader reads)."""
    return checkpoint_type(path) in types


def read_config(path: Path) -> Pi0Config:
    if not path.is_dir():
        raise CheckpointError(f"pi0 checkpoint directory {path} does not exist")
    file = path / CONFIG_FILE
    if not file.is_file():
        raise CheckpointError(f"pi0 checkpoint {path} has no {CONFIG_FILE}")
    try:
        raw = json.loads(file.read_text())
    except ValueError as error:
        raise CheckpointError(f"{file} is not JSON: {error}") from error
    return Pi0Config.from_dict(raw)


def inspect_pi0_checkpoint(path: str | Path) -> Pi0Config:
    """Check a pi0 directory completely (config, every tensor's name and shape against a model built on the meta
    device, the statistics) without keeping any weights; returns its config."""
    path = Path(path)
    config = read_config(path)
    with torch.device("meta"):
        model = Pi0(config)
    _check_tensors(path, model)
    read_stats(path, config)
    return config


def load_pi0_checkpoint(path: str | Path, dtype: torch.dtype = torch.bfloat16, device: str | torch.device = "cpu",
                        tokenizer: str | Path | None = None) -> Pi0Checkpoint:
    """The model (in `dtype`, but the suffix's projections in fp32, as LeRobot keeps them), the prompt tokenizer
    (`tokenizer`: a tokenizer.json; default the directory's) and the statistics of a pi0 directory."""
    path = Path(path)
    config = read_config(path)
    with torch.device("meta"):
        model = Pi0(config)
    prefix = _check_tensors(path, model)
    stats = read_stats(path, config)
    prompt = load_tokenizer(path, config, tokenizer)
    with safe_open(str(path / WEIGHTS_FILE), framework="pt") as f:
        names = set(f.keys())

        def read(key: str) -> torch.Tensor:
            if key == TIED_EMBEDDING[0] and prefix + key not in names:
                key = TIED_EMBEDDING[1]  # saved once under the lm_head's name: the same tied tensor
            return f.get_tensor(prefix + key)

        state = from_checkpoint(read, list(model.state_dict()))
    # clone: safetensors' buffers need not be aligned as torch allocates, and CPU kernels then round differently
    state = {k: v.to(device=device, dtype=torch.float32 if _kept_fp32(model, k) else dtype).clone()
             for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    model.eval().requires_grad_(False)
    return Pi0Checkpoint(model, prompt, stats, path, _normalizer_eps(path))


def _kept_fp32(model: Pi0, name: str) -> bool:
    """LeRobot keeps the suffix projections in fp32, and pi0.5's adaptive norms' `dense` (its norms are kept fp32)."""
    return name.split(".")[0] in model.suffix_modules or ".dense." in name


def load_tokenizer(path: Path, config: Pi0Config, tokenizer: str | Path | None = None) -> Pi0Tokenizer:
    file = Path(tokenizer) if tokenizer is not None else path / TOKENIZER_FILE
    if not file.is_file():
        where = f"the tokenizer {file} does not exist" if tokenizer is not None else f"{path} has no {TOKENIZER_FILE}"
        raise CheckpointError(f"pi0 checkpoint: {where}. {TOKENIZER_NOTE.format(real=REAL_TOKENIZER, path=path)}")
    try:
        prompt = Pi0Tokenizer.from_file(file, config.tokenizer_max_length, config.pi05)
    except Exception as error:  # not a tokenizer.json, or not PaliGemma's ids
        raise CheckpointError(f"cannot read {file} as PaliGemma's tokenizer: {error}") from error
    if prompt.vocab_size > config.vocab_size:
        raise CheckpointError(f"the tokenizer {file} has {prompt.vocab_size} ids, the model's embedding {config.vocab_size}")
    return prompt


def _check_tensors(path: Path, model: Pi0) -> str:
    """Every tensor the model needs is in model.safetensors with its shape; nothing unknown is there. Returns
    the name prefix (LeRobot's `model.` or openpi's none)."""
    file = path / WEIGHTS_FILE
    if not file.is_file():
        raise CheckpointError(f"pi0 checkpoint {path} has no {WEIGHTS_FILE}")
    try:
        with safe_open(str(file), framework="pt") as f:
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as error:
        raise CheckpointError(f"cannot read {file} as safetensors: {error}") from error
    prefixed = [k.startswith(LEROBOT_PREFIX) for k in shapes]
    if any(prefixed) and not all(prefixed):
        raise CheckpointError(f"{file} mixes names with and without LeRobot's {LEROBOT_PREFIX!r} prefix")
    prefix = LEROBOT_PREFIX if prefixed and all(prefixed) else ""
    found = {k[len(prefix):]: s for k, s in shapes.items()}
    expected = {k: tuple(v.shape) for k, v in to_checkpoint(model.state_dict()).items()}
    if TIED_EMBEDDING[0] not in found and TIED_EMBEDDING[1] in found:
        found[TIED_EMBEDDING[0]] = found[TIED_EMBEDDING[1]]
    pi05 = model.config.pi05
    other = sorted(k for k in found if k.startswith(ONLY[not pi05]))
    if other:
        raise CheckpointError(f"{file} holds {'pi0' if pi05 else 'pi0.5'}'s weights (e.g. {prefix}{other[0]}) but "
                              f"{CONFIG_FILE} says type {model.config.type!r}: the config and the weights disagree")
    missing = sorted(set(expected) - set(found))
    if missing:
        raise CheckpointError(f"{file} lacks {len(missing)} tensor(s) pi0 needs, e.g. {prefix}{missing[0]} "
                              f"(expected shape {expected[missing[0]]})")
    unexpected = sorted(set(found) - set(expected) - set(UNUSED))
    if unexpected:
        raise CheckpointError(f"{file} has {len(unexpected)} tensor(s) pi0 does not know, e.g. {prefix}{unexpected[0]} "
                              f"{found[unexpected[0]]}: a different architecture or config")
    for key, shape in expected.items():
        if found[key] != shape:
            raise CheckpointError(f"tensor {prefix}{key} has shape {found[key]} in {file.name}; this config "
                                  f"({CONFIG_FILE}) expects {shape}")
    return prefix


def _pipeline_state(path: Path, pipeline: str, step: str) -> tuple[Path, dict]:
    """The state file (and config) of the `step` of a LeRobot processor pipeline saved in `path`."""
    file = path / pipeline
    if not file.is_file():
        raise CheckpointError(f"pi0 checkpoint {path} has no {pipeline} (LeRobot's processor, which holds the "
                              f"normalisation statistics)")
    try:
        steps = json.loads(file.read_text())["steps"]
        entry = next(s for s in steps if s.get("registry_name") == step)
    except (ValueError, KeyError, TypeError, StopIteration):
        raise CheckpointError(f"{file} has no {step!r} step (LeRobot's processor pipeline of a pi0 policy)") from None
    if "state_file" not in entry:
        raise CheckpointError(f"the {step!r} step of {file} names no state_file: its statistics were not saved")
    state = path / entry["state_file"]
    if not state.is_file():
        raise CheckpointError(f"pi0 checkpoint {path} lacks the statistics file {entry['state_file']} that {pipeline} names")
    return state, entry.get("config") or {}


def _check_pi05_pipeline(path: Path, config: Pi0Config) -> None:
    """pi0.5's preprocessor as processor_pi05 saves it: its normaliser reads QUANTILES (LeRobot rebuilds the step from
    this file, not from config.json), and the state step pads to the config's max_state_dim."""
    file = path / PREPROCESSOR_FILE
    norm_map = _pipeline_state(path, PREPROCESSOR_FILE, NORMALIZER_STEP)[1].get("norm_map", {})
    for kind in ("STATE", "ACTION"):
        if norm_map.get(kind, config.norm_modes[kind]) != config.norm_modes[kind]:
            raise CheckpointError(f"{file}: the normaliser's norm_map {kind} is {norm_map[kind]!r}; pi05 here reads "
                                  f"{config.norm_modes[kind]}")
    try:
        steps = json.loads(file.read_text())["steps"]
        entry = next(s for s in steps if s.get("registry_name") == PI05_STEP)
    except StopIteration:
        raise CheckpointError(f"{file} has no {PI05_STEP!r} step: not pi0.5's pipeline (its state goes into the "
                              f"prompt there)") from None
    padded = (entry.get("config") or {}).get("max_state_dim", config.max_state_dim)
    if padded != config.max_state_dim:
        raise CheckpointError(f"{file}: {PI05_STEP} pads the state to {padded!r}, config.json's max_state_dim is "
                              f"{config.max_state_dim}")


def _normalizer_eps(path: Path) -> float:
    eps = _pipeline_state(path, PREPROCESSOR_FILE, NORMALIZER_STEP)[1].get("eps", EPS)
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or eps < 0:
        raise CheckpointError(f"{path / PREPROCESSOR_FILE}: the normaliser's eps must be a number >= 0, got {eps!r}")
    return float(eps)


def read_stats(path: Path, config: Pi0Config) -> dict:
    """{"observation.state": {"mean", "std"}, "action": {...}} (pi0.5: {"q01", "q99"}, QUANTILES): the state's from the
    normaliser, the action's from the unnormaliser (float64 arrays of the dataset's dims)."""
    names = QUANTILE_STATS if config.pi05 else ("mean", "std")
    mode = config.norm_modes["STATE"]
    if config.pi05:
        _check_pi05_pipeline(path, config)
    stats = {}
    for pipeline, step, key, dim in ((PREPROCESSOR_FILE, NORMALIZER_STEP, STATE_KEY, config.state_dim),
                                     (POSTPROCESSOR_FILE, UNNORMALIZER_STEP, ACTION_KEY, config.action_dim)):
        file, _ = _pipeline_state(path, pipeline, step)
        try:
            with safe_open(str(file), framework="pt") as f:
                tensors = {k: f.get_tensor(k) for k in f.keys() if k in [f"{key}.{n}" for n in names]}
        except Exception as error:
            raise CheckpointError(f"cannot read {file} as safetensors: {error}") from error
        entry = {}
        for stat in names:
            tensor = tensors.get(f"{key}.{stat}")
            if tensor is None:
                raise CheckpointError(f"{file.name} has no {key}.{stat}: {config.type} normalises {key} with {mode}")
            if tuple(tensor.shape) != (dim,):
                raise CheckpointError(f"{key}.{stat} in {file.name} has shape {tuple(tensor.shape)}, the config's {key} "
                                      f"has {dim} values")
            values = tensor.double().numpy()
            if not np.all(np.isfinite(values)):
                raise CheckpointError(f"{key}.{stat} in {file.name} is not finite")
            entry[stat] = values
        stats[key] = entry
    return stats


# ---------------------------------------------------------------------------------------------- writing


def save_pi0_checkpoint(model: Pi0, path: str | Path, tokenizer: Tokenizer, stats: Mapping[str, Mapping]) -> Path:
    """LeRobot's layout (PI0Policy's / PI05Policy's names under `model.`, its processor files with the statistics),
    plus tokenizer.json. `stats`: {"observation.state": {"mean", "std"}, "action": {...}} (pi0.5: "q01", "q99")."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    config = model.config
    (path / CONFIG_FILE).write_text(json.dumps(config.to_dict(), indent=2))
    tensors = {LEROBOT_PREFIX + k: v.detach().float().contiguous().cpu() for k, v in to_checkpoint(model.state_dict()).items()}
    save_file(tensors, str(path / WEIGHTS_FILE))
    features = {STATE_KEY: {"type": "STATE", "shape": [config.state_dim]},
                ACTION_KEY: {"type": "ACTION", "shape": [config.action_dim]}}
    names = QUANTILE_STATS if config.pi05 else ("mean", "std")
    flat = {f"{k}.{s}": torch.tensor(np.asarray(v[s], dtype=np.float32)) for k, v in stats.items() for s in names}
    norm = {"eps": EPS, "features": features, "norm_map": config.norm_modes}
    index = 2 if config.pi05 else 5  # the normaliser's place in LeRobot's pipeline
    pre_state, post_state = f"policy_preprocessor_step_{index}_{NORMALIZER_STEP}.safetensors", \
        f"policy_postprocessor_step_0_{UNNORMALIZER_STEP}.safetensors"
    save_file(flat, str(path / pre_state))
    save_file({k: v for k, v in flat.items() if k.startswith(ACTION_KEY + ".")}, str(path / post_state))
    tokenize = {"registry_name": "tokenizer_processor", "config": {
        "max_length": config.tokenizer_max_length, "task_key": "task", "padding_side": "right",
        "padding": "max_length", "truncation": True, "tokenizer_name": REAL_TOKENIZER}}
    device = {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}
    normalize = {"registry_name": NORMALIZER_STEP, "config": norm, "state_file": pre_state}
    start = [{"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
             {"registry_name": "to_batch_processor", "config": {}}]
    if config.pi05:  # processor_pi05: normalise first, the state then goes into the prompt
        steps = start + [normalize, {"registry_name": PI05_STEP, "config": {"max_state_dim": config.max_state_dim,
                                                                            "task_key": "task"}}, tokenize, device]
    else:
        steps = start + [{"registry_name": "pi0_new_line_processor", "config": {}}, tokenize, device, normalize]
    pre = {"name": "policy_preprocessor", "steps": steps}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": UNNORMALIZER_STEP, "config": {**norm, "features": {ACTION_KEY: features[ACTION_KEY]}},
         "state_file": post_state},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
    ]}
    (path / PREPROCESSOR_FILE).write_text(json.dumps(pre, indent=2))
    (path / POSTPROCESSOR_FILE).write_text(json.dumps(post, indent=2))
    tokenizer.save(str(path / TOKENIZER_FILE))
    return path
