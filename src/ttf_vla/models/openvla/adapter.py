"""Where TTF touches OpenVLA (`models.adapter`'s contract): one camera, two towers, a causal Llama.

1. **Vision tokens before the projector**: DINOv2's and SigLIP's features, each [B, 256, D]; the pixels each
   tower's mask compares are its own normalised input (the reference), or one shared [0, 1] RGB image
   (`pixel_space='rgb'`, the paper's equations).
2. **One layer's attention as relevance**: that decoder layer's prefill probabilities of the rows after the
   vision tokens, reduced per patch from the prompt's rows (text mode) or the last prefill row, whose output
   is the first action token (action mode).
3. **The decoder over some positions**: the Llama takes any positions, so a skipped patch's row simply does
   not enter it (its K/V stay in the cache slot of its position): `reuse.py` builds ttf-kqv and VLA-Cache on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...measure import flops
from ...fusion import TTFConfig, relevance_scores
from .llama import AttentionCapture
from .records import VISION_START
from .vision import TOWERS, split_towers


@dataclass
class OpenVLAInputs:
    """One batch's step inputs: the processor's pixel values [B, 6, H, W], the prompts [B, L] (BOS first,
    right-padded when `lengths` [B] gives their own lengths), and [B, 3, H, W] RGB for `pixel_space='rgb'`."""

    pixel_values: torch.Tensor
    input_ids: torch.Tensor
    lengths: torch.Tensor | None = None
    rgb: torch.Tensor | None = None

    def prompt_length(self, row: int) -> int:
        return self.input_ids.shape[1] if self.lengths is None else int(self.lengths[row])


class OpenVLAAdapter:
    def __init__(self, model):
        self.model = model

    def vision_tokens(self, inputs: OpenVLAInputs) -> dict[str, torch.Tensor]:
        """{tower: [B, N, D]}: each tower's patch features, as the projector takes them."""
        with flops.phase("vision"):
            return self.model.vision_backbone(inputs.pixel_values)

    def fusion_pixels(self, config: TTFConfig, inputs: OpenVLAInputs, row: int):
        """Each tower's normalised input, or the [0, 1] RGB image both towers share (`pixel_space='rgb'`)."""
        if config.pixel_space == "rgb":
            if inputs.rgb is None:
                raise ValueError("this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb=")
            return inputs.rgb[row : row + 1].to(inputs.pixel_values.device)
        return split_towers(inputs.pixel_values[row : row + 1])

    def attention_capture(self, layer: int, inputs: OpenVLAInputs | None = None) -> AttentionCapture:
        """Records decoder `layer`'s prefill probabilities of the query rows after the vision tokens."""
        return AttentionCapture(layer=layer, query_start=VISION_START + self.model.num_patches)

    def relevance(self, probs: torch.Tensor, inputs: OpenVLAInputs, row: int, config: TTFConfig) -> torch.Tensor:
        """Stream `row`'s relevance [1, N] from its own prompt rows (never the padding after them)."""
        own = probs[row : row + 1, :, : inputs.prompt_length(row) - 1]
        return scores_from(own, self.model.num_patches, config.attention_source, config.max_text_rows)

    def decoder_rows(self, features: dict[str, torch.Tensor], inputs: OpenVLAInputs, skipped: torch.Tensor | None):
        """Embeddings and positions of the rows that enter the decoder: all of them, or all but the sequence
        positions `skipped` (whose patches then need no projector either)."""
        model, input_ids = self.model, inputs.input_ids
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
        rest = torch.arange(VISION_START + n, seq, device=device)
        return embeds, torch.cat([torch.zeros(1, dtype=torch.long, device=device), vision, rest])


def scores_from(probs: torch.Tensor, num_patches: int, source: str = "text", max_text_rows: int | None = 35) -> torch.Tensor:
    """Per-patch relevance [B, N] from captured probabilities [B, heads, Q, K] of the rows after the vision
    tokens: the mean of the first `max_text_rows` prompt rows (text), or the last prefill row (action)."""
    rows: slice | int = -1 if source == "action" else slice(0, max_text_rows)
    return relevance_scores(probs, VISION_START, num_patches, rows)


def pad_prompts(prompts: list[list[int]], pad_id: int, device=None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Prompts of their own lengths, right-padded: input_ids [B, L_max] and lengths [B] (None when every
    prompt has the longest length: nothing is padded)."""
    if not prompts or any(len(p) < 2 for p in prompts):
        raise ValueError("each prompt needs BOS and at least one token")
    longest = max(len(p) for p in prompts)
    ids = torch.full((len(prompts), longest), pad_id, dtype=torch.long, device=device)
    for row, prompt in enumerate(prompts):
        ids[row, : len(prompt)] = torch.tensor(prompt, dtype=torch.long)
    if all(len(p) == longest for p in prompts):
        return ids, None
    return ids, torch.tensor([len(p) for p in prompts], dtype=torch.long, device=device)
