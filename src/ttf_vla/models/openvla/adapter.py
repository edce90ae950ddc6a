"""Where TTF touches OpenVLA: three touch points, and the plain TTF step built from them.

TTF itself (`ttf_vla.fusion`) knows no model. Each step it decides, per patch and per tower, whether to
keep the previous (fused) token, from the pixels each tower sees and one decoder layer's attention. A
model family supports it with one file like this one, which answers three questions:

1. **Vision tokens before the projector** (`vision_tokens`), per tower, and the pixels each tower's
   mask compares (`fusion_pixels`). OpenVLA: DINOv2 and SigLIP features, each [B, 256, D], each with
   its own normalised input (the reference), or one shared [0, 1] RGB image (the paper's equations).
2. **One layer's attention over the vision positions** (`attention_capture`, `relevance`): the
   probabilities of one decoder layer's prefill, computed beside the fast kernel for that layer only,
   reduced to one relevance score per patch from the prompt rows (text mode) or the last prefill row
   (action mode).
3. **A decoder forward over some positions only** (`decoder_rows`): the rows whose tokens must be
   recomputed, at their true positions, the others' K/V read from the previous step's cache (the
   Llama takes any positions; `models/openvla/reuse.py` builds ttf-kqv and VLA-Cache on it).

Plain TTF needs 1 and 2 (`ttf_step`). To port TTF to another VLA (a second camera, another decoder),
write these functions for its model and a step like `ttf_step`; `fusion.TemporalFusion` takes any
number of named token groups.
"""

from __future__ import annotations

import torch

from ... import flops
from ...fusion import TemporalFusion, TTFConfig, relevance_scores
from .actions import ACTION_DIM
from .llama import AttentionCapture, generate_greedy
from .records import VISION_START, StepOutput
from .vision import TOWERS, split_towers


# ---------------------------------------------------------------------------------------------- 1


def vision_tokens(model, pixel_values: torch.Tensor) -> dict[str, torch.Tensor]:
    """{tower: [B, N, D]}: each tower's patch features, as the projector takes them."""
    with flops.phase("vision"):
        return model.vision_backbone(pixel_values)


def fusion_pixels(config: TTFConfig, pixel_values: torch.Tensor, rgb: torch.Tensor | None):
    """What TTF's pixel detector compares: each tower's normalised input (the reference), or the [0, 1]
    RGB image shared by both towers (`pixel_space='rgb'`)."""
    if config.pixel_space == "rgb":
        if rgb is None:
            raise ValueError("this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb=")
        return rgb.to(pixel_values.device)
    return split_towers(pixel_values)


# ---------------------------------------------------------------------------------------------- 2


def attention_capture(model, layer: int) -> AttentionCapture:
    """Records decoder `layer`'s prefill probabilities of the query rows after the vision tokens."""
    return AttentionCapture(layer=layer, query_start=VISION_START + model.num_patches)


def relevance(model, probs: torch.Tensor, source: str = "text", max_text_rows: int | None = 35) -> torch.Tensor:
    """Per-patch relevance [B, N] from captured probabilities [B, heads, Q, K] of the rows after the vision
    tokens: the mean of the first `max_text_rows` prompt rows (text), or the last prefill row, whose output
    is the first action token (action)."""
    rows: slice | int = -1 if source == "action" else slice(0, max_text_rows)
    return relevance_scores(probs, VISION_START, model.num_patches, rows)


# ---------------------------------------------------------------------------------------------- 3


def decoder_rows(model, features: dict[str, torch.Tensor], input_ids: torch.Tensor, skipped: torch.Tensor | None):
    """Embeddings and positions of the rows that enter the decoder: all of them, or all but the sequence
    positions `skipped` (whose patches then need no projector either)."""
    n = model.num_patches
    with flops.phase("projector"):
        tokens = torch.cat([features[t] for t in TOWERS], dim=-1)
        if skipped is not None:
            kept = torch.ones(n, dtype=torch.bool, device=tokens.device)
            kept[skipped.to(tokens.device) - VISION_START] = False
            tokens = tokens[:, kept]
        patches = model.projector(tokens)
    embeds = model.embed_sequence(input_ids, patches)
    seq = VISION_START + n + input_ids.shape[1] - 1
    device = embeds.device
    if skipped is None:
        return embeds, torch.arange(seq, device=device)
    vision = kept.nonzero().flatten().to(device) + VISION_START
    return embeds, torch.cat([torch.zeros(1, dtype=torch.long, device=device), vision, torch.arange(VISION_START + n, seq, device=device)])


# ---------------------------------------------------------------------------------------------- the step


def ttf_step(model, pixel_values: torch.Tensor, input_ids: torch.Tensor, fusion: TemporalFusion | None,
             rgb: torch.Tensor | None = None) -> StepOutput:
    """One policy query with plain TTF (or none): towers, fusion, projector, decoder, next step's scores."""
    features = vision_tokens(model, pixel_values)
    record = None
    if fusion is not None:
        features, record = fusion.fuse(features, fusion_pixels(fusion.config, pixel_values, rgb))
    embeds, positions = decoder_rows(model, features, input_ids, None)
    capture = None
    if fusion is not None and fusion.needs_attention:
        capture = attention_capture(model, fusion.config.attention_layer)
    token_ids, first_logits = generate_greedy(model.language_model, embeds, ACTION_DIM, capture=capture)
    if capture is not None:
        c = fusion.config
        fusion.observe_attention(relevance(model, capture.probs, c.attention_source, c.max_text_rows))
    return StepOutput(token_ids, first_logits, record)


def pad_prompts(prompts: list[list[int]], pad_id: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Prompts of their own lengths, right-padded: input_ids [B, L_max] and lengths [B]."""
    if not prompts or any(len(p) < 2 for p in prompts):
        raise ValueError("each prompt needs BOS and at least one token")
    longest = max(len(p) for p in prompts)
    ids = torch.full((len(prompts), longest), pad_id, dtype=torch.long, device=device)
    for row, prompt in enumerate(prompts):
        ids[row, : len(prompt)] = torch.tensor(prompt, dtype=torch.long)
    return ids, torch.tensor([len(p) for p in prompts], dtype=torch.long, device=device)


def ttf_step_batch(model, pixel_values: torch.Tensor, input_ids: torch.Tensor, lengths: torch.Tensor,
                   fusions: list[TemporalFusion | None], rgb: torch.Tensor | None = None) -> list[StepOutput]:
    """`ttf_step` for B episode streams at once, one StepOutput each: the towers, the projector and the
    decoder run batched; each stream's TTF state fuses its own row and reads its own attention rows.

    input_ids [B, L_max] are the prompts right-padded (`pad_prompts`), `lengths` [B] their true lengths;
    the padding sits after each row's prompt, so its real rows never attend to it (causal), and its
    action tokens overwrite it (`generate_greedy`'s lengths).
    """
    b = pixel_values.shape[0]
    if len(fusions) != b or lengths.shape != (b,) or input_ids.shape[0] != b:
        raise ValueError(f"a batch of {b} images needs {b} prompts, lengths and fusion states; got "
                         f"{input_ids.shape[0]}, {tuple(lengths.shape)} and {len(fusions)}")
    layers = {f.config.attention_layer for f in fusions if f is not None and f.needs_attention}
    if len(layers) > 1:
        raise ValueError(f"streams batched together must read one attention layer, got layers {sorted(layers)}")
    features = vision_tokens(model, pixel_values)
    records = [None] * b
    if any(f is not None for f in fusions):
        rows = {t: list(features[t].split(1)) for t in TOWERS}
        for i, fusion in enumerate(fusions):
            if fusion is not None:
                own_rgb = None if rgb is None else rgb[i : i + 1]
                fused, records[i] = fusion.fuse({t: rows[t][i] for t in TOWERS},
                                                fusion_pixels(fusion.config, pixel_values[i : i + 1], own_rgb))
                for t in TOWERS:
                    rows[t][i] = fused[t]
        features = {t: torch.cat(rows[t]) for t in TOWERS}
    embeds, _ = decoder_rows(model, features, input_ids, None)
    capture = attention_capture(model, layers.pop()) if layers else None
    sequence_lengths = lengths.to(embeds.device) + VISION_START + model.num_patches - 1
    token_ids, first_logits = generate_greedy(model.language_model, embeds, ACTION_DIM, capture=capture,
                                              lengths=sequence_lengths)
    for i, fusion in enumerate(fusions):
        if capture is not None and fusion is not None and fusion.needs_attention:
            c = fusion.config  # this stream's own prompt rows: not the padding after them
            own = capture.probs[i : i + 1, :, : int(lengths[i]) - 1]
            fusion.observe_attention(relevance(model, own, c.attention_source, c.max_text_rows))
    return [StepOutput(token_ids[i : i + 1], first_logits[i : i + 1], records[i]) for i in range(b)]
