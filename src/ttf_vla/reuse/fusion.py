"""TTF on VLA-Cache: token fusion whose mask comes from VLA-Cache's importance scores.

The paper (Configuration Strategy): "Since VLA-Cache uses patch importance scoring, we directly utilize
its scores for patch selection", with task-adaptive fusion rates (30% Object/Spatial/Long, 50% Goal).
Its code is unreleased; our reading, configurable through `VLACacheConfig`:

- importance = the previous step's text-to-vision attention of VLA-Cache's layer (the scores it evicts
  with), one mask per patch, shared by both towers;
- ``target`` (default): at each non-keyframe step exactly round(rate * N) patches are fused, the least
  important ones. This is TTF's attention-only mode with k = N - round(rate * N);
- ``cap``: only VLA-Cache's reusable patches (static and not task-relevant) may be fused, at most
  round(rate * N) of them;
- ``rank=similarity`` fuses the most similar raw patches first instead of the least important;
- TTF's keyframes still apply (every K-th step fuses nothing), or its rolling refresh (`refresh=rolling`).

A subclass of `ttf_vla.fusion.TemporalFusion` (same state, statistics, reset and keyframes; only the
mask differs), so policies, reports and videos use it alike.
"""

from __future__ import annotations

from typing import Mapping

import torch

from ..fusion import FusionStep, TemporalFusion, TTFConfig, topk_mask
from .config import VLACacheConfig


class ImportanceFusion(TemporalFusion):
    """`TemporalFusion` whose non-keyframe mask comes from VLA-Cache's importance scores."""

    def __init__(self, config: TTFConfig, vla_cache: VLACacheConfig, keep_history: bool = False):
        self.vla_cache = vla_cache
        super().__init__(config, keep_history=keep_history)

    @property
    def needs_attention(self) -> bool:
        return True

    def recompute_mask(
        self, batch: int, similarity: torch.Tensor | None = None, reusable: torch.Tensor | None = None
    ) -> torch.Tensor:
        """[B, N] bool, True = recompute, for a non-keyframe step."""
        if self._scores is None:
            raise RuntimeError(
                "TTF on VLA-Cache needs the previous step's importance scores, but none were observed "
                "(no silent fallback to full recomputation)"
            )
        v, n = self.vla_cache, self.config.num_patches
        scores = self._scores
        if scores.shape[0] != batch:
            raise ValueError(f"importance scores are for batch {scores.shape[0]}, tokens for batch {batch}")
        if v.fusion_rank == "importance":
            key = scores.float()  # high importance = recomputed first
        else:
            if similarity is None:
                raise ValueError("fusion_rank='similarity' needs the raw-patch similarity of this step")
            key = -similarity.float()  # low similarity = recomputed first
        if v.fusion_limit == "cap":
            if reusable is None:
                raise ValueError("fusion_limit='cap' needs VLA-Cache's reusable mask of this step")
            key = torch.where(reusable, key, torch.full_like(key, float("inf")))  # never fused
            fused = (reusable.sum(dim=1).clamp(max=v.fused_per_step)).tolist()
        else:
            fused = [v.fused_per_step] * batch
        return torch.cat([topk_mask(key[i : i + 1], n - fused[i]) for i in range(batch)])

    def fuse(
        self,
        tokens: Mapping[str, torch.Tensor],
        similarity: torch.Tensor | None = None,
        reusable: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], FusionStep]:
        n = self.config.num_patches
        shapes = {tuple(x.shape[:2]) for x in tokens.values()}
        if len(shapes) != 1 or next(iter(shapes))[1] != n:
            raise ValueError(f"tokens must all be [B, {n}, D], got {[tuple(x.shape) for x in tokens.values()]}")
        batch = next(iter(shapes))[0]
        device = next(iter(tokens.values())).device
        if self.next_is_keyframe:
            recompute = {t: torch.ones(batch, n, dtype=torch.bool, device=device) for t in tokens}
            step = FusionStep(self.step, True, recompute)
        else:
            if set(self._tokens) != set(tokens):
                raise ValueError("towers changed within an episode; call reset() first")
            mask = self.recompute_mask(batch, similarity, reusable)
            recompute, refreshed = self._refresh({t: mask for t in tokens}, batch, device)
            step = FusionStep(self.step, False, recompute, refreshed=refreshed)
        return self.apply(tokens, step, None), step
