"""Small random pi0 models in LeRobot's checkpoint layout, with a tiny tokenizer of PaliGemma's layout, offline.

The sizes are small but the architecture is pi0's: SigLIP as timm's So400m/14 at 224 (256 patches), PaliGemma's
Gemma and a narrower action expert of the same depth and heads, multi-query attention (1 K/V head), three camera
slots (the third an empty camera, as LeRobot's LIBERO fine-tunes), chunk 50, state/action padded to 32, 10 steps.
`variant="pi05"`: pi0.5's (adaptive norms in the expert, the state in a 200-token prompt, quantile statistics).
"""

from __future__ import annotations

import functools
import json
import string
from pathlib import Path

import numpy as np
import torch
from tokenizers import AddedToken, Tokenizer, decoders, normalizers
from tokenizers.models import BPE

from ..openvla.tiny_tokenizer import _LIBERO_INSTRUCTIONS
from ..openvla.tokenizer import require_supported_tokenizers
from ..oft.tiny import PROPRIO_Q01, PROPRIO_Q99
from .checkpoint import Pi0Checkpoint, save_pi0_checkpoint
from .config import GemmaSize, Pi0Config, VisionSize
from .gemma import AdaptiveRMSNorm, GemmaRMSNorm
from .model import Pi0
from .tokenizer import BOS_TOKEN, EOS_TOKEN, PAD_TOKEN, UNK_TOKEN, Pi0Tokenizer

SIZES = {
    "tiny": dict(vision=VisionSize(width=32, depth=2, num_heads=2, mlp_dim=64),
                 paligemma=GemmaSize(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
                 expert=GemmaSize(width=32, depth=4, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16)),
    "mid": dict(vision=VisionSize(width=192, depth=6, num_heads=3, mlp_dim=768),
                paligemma=GemmaSize(width=384, depth=8, mlp_dim=1536, num_heads=8, num_kv_heads=1, head_dim=48),
                expert=GemmaSize(width=192, depth=8, mlp_dim=768, num_heads=8, num_kv_heads=1, head_dim=48)),
}
TINY_VOCAB = 1024
# Gemma's ids: <pad> 0, <eos> 1, <bos> 2, <unk> 3, "\n" 108, the byte pieces from 217; learned pieces after them.
NEWLINE_ID, BYTE_OFFSET = 108, 217
SPACE = "▁"
VARIANTS = ("pi0", "pi05")


def pi0_config(size: str = "tiny", variant: str = "pi0") -> Pi0Config:
    if size not in SIZES:
        raise ValueError(f"unknown pi0 model size {size!r}; accepted: {', '.join(SIZES)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown pi0 variant {variant!r}; accepted: {', '.join(VARIANTS)}")
    pi05 = variant == "pi05"
    return Pi0Config(**SIZES[size], vocab_size=TINY_VOCAB, paligemma_variant=None, action_expert_variant=None,
                     tokenizer_max_length=200 if pi05 else 48, pi05=pi05)


def example_stats(config: Pi0Config) -> dict:
    """LIBERO-like statistics of the state (eef position, axis-angle, finger joints) and the 7-d action: mean/std,
    or (pi0.5) q01/q99."""
    low, high = np.array(PROPRIO_Q01), np.array(PROPRIO_Q99)
    if (config.state_dim, config.action_dim) != (8, 7):
        raise ValueError(f"the example statistics are LIBERO's (state 8, action 7), not {config.state_dim} / {config.action_dim}")
    if config.pi05:
        return {"observation.state": {"q01": low, "q99": high},
                "action": {"q01": np.array([-0.75, -0.8, -0.9, -0.1, -0.15, -0.2, -1.0]),
                           "q99": np.array([0.8, 0.85, 0.9, 0.12, 0.16, 0.2, 1.0])}}
    state = {"mean": (low + high) / 2, "std": (high - low) / 4}
    action = {"mean": np.array([0.0] * 6 + [0.1]), "std": np.array([0.3, 0.35, 0.4, 0.05, 0.07, 0.08, 0.99])}
    return {"observation.state": state, "action": action}


def build_pi0_model(config: Pi0Config, seed: int = 0) -> Pi0:
    """Random weights, deterministic for a seed; the (1 + w) norms get random w, and pi0.5's adaptive norms a random
    `dense` (openpi starts it at zero, which would hide scale, shift and gate), so a wrong norm shows."""
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        model = Pi0(config)
        for module in model.modules():
            if isinstance(module, GemmaRMSNorm):
                torch.nn.init.normal_(module.weight, std=0.2)
            elif isinstance(module, AdaptiveRMSNorm):
                torch.nn.init.normal_(module.dense.weight, std=0.2 / module.dense.in_features ** 0.5)
                torch.nn.init.normal_(module.dense.bias, std=0.2)
        torch.nn.init.normal_(model.language.embed_tokens.weight, std=0.05)
    finally:
        torch.random.set_rng_state(generator_state)
    return model.eval().requires_grad_(False)


def make_pi0_checkpoint(path: str | Path, size: str = "tiny", seed: int = 0, variant: str = "pi0") -> Path:
    """Write a random pi0 (or pi0.5) of `size` in LeRobot's layout (config.json, model.safetensors, the processor
    files with the statistics) and the tiny tokenizer.json."""
    config = pi0_config(size, variant)
    return save_pi0_checkpoint(build_pi0_model(config, seed), path, build_tiny_tokenizer(), example_stats(config))


def random_pi0_checkpoint(size: str = "tiny", seed: int = 0, dtype: torch.dtype = torch.float32,
                          variant: str = "pi0") -> Pi0Checkpoint:
    """An in-memory pi0 (or pi0.5) checkpoint of `size` (no files), for tests and benchmarks."""
    config = pi0_config(size, variant)
    model = build_pi0_model(config, seed).to(dtype)
    for name in model.suffix_modules:
        getattr(model, name).float()  # as the loader: the suffix projections stay fp32
    for module in model.expert.modules():
        if isinstance(module, AdaptiveRMSNorm):
            module.dense.float()  # and the adaptive norms' dense
    tokenizer = tiny_pi0_tokenizer(config.tokenizer_max_length, config.pi05)
    return Pi0Checkpoint(model, tokenizer, example_stats(config), path=None)


# ---------------------------------------------------------------------------------------------- tokenizer


def _pieces() -> list[str]:
    return [SPACE, *sorted(set(string.printable) - set(string.whitespace))]


def _train_merges() -> list[tuple[str, str]]:
    """BPE merges learned word by word on the LIBERO instructions (no merge spans a word's leading ▁)."""
    require_supported_tokenizers()
    from tokenizers import pre_tokenizers
    from tokenizers.trainers import BpeTrainer  # only here: building the tiny tokenizer is training

    trainer_tok = Tokenizer(BPE(unk_token=UNK_TOKEN))
    trainer_tok.normalizer = normalizers.Replace(" ", SPACE)
    trainer_tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(SPACE, behavior="merged_with_next"),
        pre_tokenizers.Punctuation(behavior="isolated"),
        pre_tokenizers.Digits(individual_digits=True),
    ])
    budget = TINY_VOCAB - BYTE_OFFSET - 256 - len(_pieces())
    trainer = BpeTrainer(vocab_size=len(_pieces()) + budget, min_frequency=2, show_progress=False, special_tokens=[],
                         initial_alphabet=_pieces())
    trainer_tok.train_from_iterator(list(_LIBERO_INSTRUCTIONS), trainer=trainer)
    merges = json.loads(trainer_tok.to_str())["model"]["merges"]
    return [tuple(m) if isinstance(m, list) else tuple(m.split(" ", 1)) for m in merges]


@functools.lru_cache(maxsize=1)
def _tiny_tokenizer_json() -> str:
    merges = _train_merges()
    singles = _pieces()
    learned, seen = [], set(singles)
    for left, right in merges:
        if left + right not in seen:
            seen.add(left + right)
            learned.append(left + right)
    filler = lambda i: f"<unused{i}>"  # noqa: E731  (unreachable from text, as Gemma's unused ids)
    pieces = [PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN] + [filler(i) for i in range(4, NEWLINE_ID)] + ["\n"]
    pieces += [filler(i) for i in range(len(pieces), BYTE_OFFSET)]
    pieces += [f"<0x{byte:02X}>" for byte in range(256)] + singles + learned
    if len(pieces) > TINY_VOCAB:
        raise RuntimeError(f"the tiny tokenizer has {len(pieces)} pieces, more than its {TINY_VOCAB} ids")
    pieces += [filler(i) for i in range(len(pieces), TINY_VOCAB)]
    vocab = {piece: i for i, piece in enumerate(pieces)}
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token=UNK_TOKEN, fuse_unk=True, byte_fallback=True))
    tok.normalizer = normalizers.Replace(" ", SPACE)  # Gemma's: no dummy prefix
    tok.decoder = decoders.Sequence([decoders.Replace(SPACE, " "), decoders.ByteFallback(), decoders.Fuse()])
    from tokenizers import processors

    tok.post_processor = processors.TemplateProcessing(single=f"{BOS_TOKEN} $A", pair=f"{BOS_TOKEN} $A $B",
                                                       special_tokens=[(BOS_TOKEN, 2)])
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in (PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN)])
    tok.add_tokens([AddedToken("\n", normalized=False)])  # Gemma keeps "\n" whole
    return tok.to_str()


def build_tiny_tokenizer() -> Tokenizer:
    """A tokenizer of PaliGemma's id layout (specials at 0..3, "\\n" 108, byte fallback, no dummy prefix), trained on
    the LIBERO instructions; a fresh object per call."""
    return Tokenizer.from_str(_tiny_tokenizer_json())


def tiny_pi0_tokenizer(max_length: int = 48, pi05: bool = False) -> Pi0Tokenizer:
    return Pi0Tokenizer(build_tiny_tokenizer(), max_length, pi05)
