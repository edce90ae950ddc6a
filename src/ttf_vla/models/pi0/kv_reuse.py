"""K/V reuse on pi0's prefix (the `ttf-kqv` setting): the fused image tokens skip PaliGemma's layers.

On a query that is not a keyframe, each camera's patches whose SigLIP token TTF fused do not run through the
prefix: their K/V at every layer are the ones the episode's `PrefixCache` holds from the last query that
computed them. Every other prefix row (the recomputed patches, an absent camera's masked slot, the prompt and
its padding) runs at its true position, writes its new K/V into its slot and attends to the whole cache; the
suffix's Euler steps then read the whole cache, as always.

The prefix is bidirectional, so a skipped row's true K/V depend on every new prefix token (the recomputed
patches, the prompt): keeping the old ones is an approximation, as on OpenVLA-OFT (docs/oft.md), bounded by the
keyframes (every K-th query recomputes every row). `benchmarks/pi0_query.py` measures how far it moves the chunk.
A keyframe, or a query whose prefix pad mask differs from the cached one (another prompt length, another set of
cameras), starts the cache over; a non-keyframe query with no cache raises.
"""

from __future__ import annotations

import torch

from ...fusion import CameraFusion, FusionStep
from .adapter import TOWER, Pi0Inputs


class Pi0KVReuse:
    """One episode stream's prefix cache for K/V reuse; `reset()` with the TTF state."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.cache = None  # the PrefixCache the last query left
        self.pad: torch.Tensor | None = None  # its prefix pad mask [1, prefix]
        self.skipped: torch.Tensor | None = None  # the slots the last query did not run (None: it ran every row)
        self.rows = 0  # rows the last query ran through the prefix

    def plan(self, model, steps: dict[str, FusionStep], pad: torch.Tensor) -> torch.Tensor | None:
        """The prefix slots whose rows skip this query (sorted), or None: every row runs and the cache starts over
        (a keyframe, another pad mask, or nothing fused)."""
        keyframe = all(step.is_keyframe for step in steps.values())
        if not keyframe and self.cache is None:
            raise RuntimeError("pi0 K/V reuse: a query that is not a keyframe, but no prefix cache from an earlier "
                               "query (reset the TTF state with the reuse state; no silent fallback)")
        if keyframe or self.pad is None or self.pad.shape != pad.shape or not torch.equal(self.pad, pad):
            return None  # a new prompt length or camera set moves what the cached rows attended to: start over
        n = model.config.num_patches
        skip = torch.zeros(pad.shape[1], dtype=torch.bool, device=pad.device)
        for camera, step in steps.items():
            slot = model.cameras.index(camera)
            skip[slot * n : (slot + 1) * n] = ~step.recompute[TOWER][0].to(pad.device)
        skipped = torch.nonzero(skip).flatten()
        return skipped if skipped.numel() else None  # nothing fused: the plain prefill, exactly


def reuse_step(model, inputs: Pi0Inputs, state: torch.Tensor, noise: torch.Tensor, fusion: CameraFusion,
               reuse: Pi0KVReuse) -> tuple[torch.Tensor, dict[str, FusionStep]]:
    """One pi0 query of one stream with K/V reuse: SigLIP and the fusion per camera, the prefix over the rows
    that run (the others' K/V the cache's), the ten Euler steps over the whole cache, the next relevance.
    The normalised actions [1, chunk, max_action_dim] and each camera's FusionStep."""
    if fusion is None:
        raise ValueError("pi0 K/V reuse skips the rows of the tokens TTF fused: it needs the TTF state (fusion=)")
    if inputs.lang_tokens.shape[0] != 1:
        raise ValueError(f"pi0 K/V reuse runs one episode stream (batch 1), got batch {inputs.lang_tokens.shape[0]}")
    adapter = model.ttf
    tokens, steps = fusion.fuse(adapter.vision_tokens(inputs), adapter.fusion_pixels(fusion.config, inputs, 0))
    pad = model.prefix_pad(inputs.camera_masks(model.cameras), inputs.lang_masks)
    skipped = reuse.plan(model, steps, pad)
    embeds, slots = adapter.decoder_rows(tokens, inputs, skipped)
    capture = adapter.attention_capture(fusion.config.attention_layer, inputs, skipped) if fusion.needs_attention else None
    if skipped is None:
        reuse.cache, reuse.pad = None, None  # a failure below must not leave a cache of another prefix behind
        cache = model.prefill(embeds, pad, capture)
    else:
        cache = model.prefill(embeds, pad, capture, reuse.cache, slots)
    reuse.cache, reuse.pad, reuse.skipped, reuse.rows = cache, pad.clone(), skipped, embeds.shape[1]
    actions = model.denoise(cache, pad, state, noise)
    if capture is not None:
        if capture.probs is None:  # never fall back to recomputing everything (SPEC 3)
            raise RuntimeError(f"TTF reads layer {capture.layer}'s prefix attention probabilities, but none were captured")
        fusion.observe_attention(adapter.relevance(capture.probs, inputs, 0, fusion.config))
    return actions, steps
