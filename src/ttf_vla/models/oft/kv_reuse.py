"""K/V reuse on OpenVLA-OFT (what ttf-kqv does on OpenVLA), kept apart until it is shown to hold.

On a query that is not a keyframe, the patch positions whose tokens TTF fused in both towers of their camera
skip the decoder: their K/V at every layer are the ones the cache holds from the last query that computed
them. Every other row runs (BOS, the recomputed patches, the proprio token, the prompt, the placeholders,
</s>) and writes its new K/V. Under OFT's bidirectional attention a skipped row's true K/V depends on all of
those new rows too, so this is a different approximation from OpenVLA's causal one (docs/oft.md);
`benchmarks/oft_kv_reuse.py` measures how far it moves the chunk.
"""

from __future__ import annotations

import torch

from ...fusion import FusionStep
from ..openvla.llama import KVCache
from ..openvla.records import VISION_START
from ..openvla.vision import TOWERS
from .adapter import OFTStepOutput


class KVReuse:
    """One episode's decoder cache for OFT K/V reuse; `reset()` with the TTF state."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.cache: KVCache | None = None
        self.skipped = 0  # rows the last query did not run

    def plan(self, model, steps: dict[str, FusionStep], length: int, dtype, device) -> tuple[KVCache, torch.Tensor | None]:
        """The cache to run this query's sequence of `length` rows with, and the positions whose rows skip the
        decoder (None: none, on a keyframe)."""
        keyframe = all(step.is_keyframe for step in steps.values())
        fresh = self.cache is None or self.cache.capacity != length
        if fresh and not keyframe and self.cache is None:
            raise RuntimeError("OFT K/V reuse: a non-keyframe query but no cache from an earlier one (no silent fallback)")
        if keyframe or fresh:  # a new prompt length also starts over: the rows after the patches moved
            self.cache = KVCache.for_config(model.vla.language_model.config, 1, length, dtype, device)
            self.skipped = 0
            return self.cache, None
        n = model.config.patches_per_image
        skip = torch.zeros(length, dtype=torch.bool, device=device)
        for i, step in enumerate(steps.values()):
            fused_in_both = torch.stack([~step.recompute[t][0] for t in TOWERS]).all(dim=0)
            skip[VISION_START + i * n : VISION_START + (i + 1) * n] = fused_in_both.to(device)
        self.skipped = int(skip.sum())
        return self.cache, torch.nonzero(skip).flatten()


def reuse_step(model, inputs, fusion, reuse: KVReuse):
    """One OFT query of one stream with K/V reuse: towers, per-camera fusion, the rows of the patches fused in
    both towers left out of the decoder (their K/V the cache's), the action head, the next relevance."""
    if fusion is None:
        raise ValueError("OFT K/V reuse skips the rows of the tokens TTF fused: it needs the TTF state (fusion=)")
    if inputs.pixel_values.shape[0] != 1:
        raise ValueError(f"OFT K/V reuse runs one episode stream (batch 1), got batch {inputs.pixel_values.shape[0]}")
    adapter = model.ttf
    tokens, steps = fusion.fuse(adapter.vision_tokens(inputs), adapter.fusion_pixels(fusion.config, inputs, 0))
    length = len(inputs.prompts[0])
    cache, skipped = reuse.plan(model, steps, model.sequence_length(length), model.dtype, model.device)
    embeds, positions = adapter.decoder_rows(tokens, inputs, skipped)
    positions = None if skipped is None else positions  # a keyframe runs every row, writing the cache
    capture = adapter.attention_capture(fusion.config.attention_layer, inputs) if fusion.needs_attention else None
    actions = model.decode_actions(embeds, length, capture, cache, positions)
    if capture is not None:
        fusion.observe_attention(adapter.relevance(capture.probs, inputs, 0, fusion.config))
    return OFTStepOutput(actions, steps)
