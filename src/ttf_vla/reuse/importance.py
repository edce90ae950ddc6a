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

Only the mask differs from TTF's: `ImportanceMasks` is a mask source (`ttf_vla.fusion.MaskSource`) of a
`TemporalFusion`, whose `fuse(tokens, pixels, cues)` is every fusion's. This step's raw-patch similarity
and reusable mask arrive as `StepCues` from VLA-Cache's step (`models.openvla.reuse.reuse_step`), the one
step that computes them; the source states that setting (`reuse_setting`), so other steps refuse it.
"""

from __future__ import annotations

import torch

from ..fusion import SourceMasks, StepCues, TemporalFusion, TTFConfig, topk_mask
from .config import VLA_CACHE_TTF, VLACacheConfig


class ImportanceMasks:
    """Mask source of `vla-cache+ttf`: the non-keyframe mask from VLA-Cache's importance scores (the
    observed attention), by `vla_cache`'s fusion_rank and fusion_limit."""

    label = "VLA-Cache's importance scores"
    reuse_setting = VLA_CACHE_TTF

    def __init__(self, vla_cache: VLACacheConfig):
        self.vla_cache = vla_cache

    def needs_attention(self, config: TTFConfig) -> bool:
        return True  # the importance scores are the observed attention, whatever config.mode says

    def masks(self, config, towers, batch, pixels, previous_pixels, scores, topk, cues) -> SourceMasks:
        mask = self.recompute_mask(config.num_patches, batch, scores, cues)
        return SourceMasks({t: mask for t in towers})  # one mask per patch, both towers

    def recompute_mask(self, num_patches: int, batch: int, scores: torch.Tensor | None,
                       cues: StepCues | None) -> torch.Tensor:
        """[B, N] bool, True = recompute, for a non-keyframe step."""
        if scores is None:
            raise RuntimeError(
                "TTF on VLA-Cache needs the previous step's importance scores, but none were observed "
                "(no silent fallback to full recomputation)"
            )
        v, n = self.vla_cache, num_patches
        similarity = cues.similarity if cues is not None else None
        reusable = cues.reusable if cues is not None else None
        if scores.shape[0] != batch:
            raise ValueError(f"importance scores are for batch {scores.shape[0]}, tokens for batch {batch}")
        if v.fusion_rank == "importance":
            key = scores.float()  # high importance = recomputed first
        else:
            if similarity is None:
                raise ValueError("fusion_rank='similarity' needs this step's raw-patch similarity (cues.similarity)")
            key = -similarity.float()  # low similarity = recomputed first
        if v.fusion_limit == "cap":
            if reusable is None:
                raise ValueError("fusion_limit='cap' needs VLA-Cache's reusable mask of this step (cues.reusable)")
            key = torch.where(reusable, key, torch.full_like(key, float("inf")))  # never fused
            fused = (reusable.sum(dim=1).clamp(max=v.fused_per_step)).tolist()
        else:
            fused = [v.fused_per_step] * batch
        return torch.cat([topk_mask(key[i : i + 1], n - fused[i]) for i in range(batch)])


class ImportanceFusion(TemporalFusion):
    """A `TemporalFusion` whose mask source is `ImportanceMasks(vla_cache)`; nothing else differs."""

    def __init__(self, config: TTFConfig, vla_cache: VLACacheConfig, keep_history: bool = False):
        super().__init__(config, keep_history=keep_history, source=ImportanceMasks(vla_cache))

    @property
    def vla_cache(self) -> VLACacheConfig:
        return self.source.vla_cache
