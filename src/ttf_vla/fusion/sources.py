"""Where a non-keyframe step's recompute masks come from: a fusion's mask source.

`TemporalFusion` keeps what every fusion shares: keyframes and the rolling refresh, the previous tokens,
pixels and attention scores, the statistics. Its mask source answers one question: which patches of this
non-keyframe step are recomputed. TTF's own is `DetectorMasks` (pixel change and the attention top-k); TTF on
VLA-Cache's is `ttf_vla.reuse.ImportanceMasks`. Every fusion's `fuse(tokens, pixels, cues)` is the same; a
source reads what it needs of those, the previous step's state and the observed scores.

`StepCues` carries what a reuse setting's step measured beside the pixels (VLA-Cache: the raw patches'
similarity, its reusable mask). Only a source that states such a setting (`reuse_setting`) accepts them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple, Protocol, Sequence

import torch

from .config import TTFConfig
from .detectors import combine_masks, pixel_change_mask, topk_mask


@dataclass(frozen=True)
class StepCues:
    """What a reuse setting's step measured of this frame, for a mask source that follows it. Either may be
    None when that step did not measure it (a first frame has no previous one to compare with).

    similarity: [B, N] float, each patch's similarity to the same patch of the previous frame (higher = more
        alike). VLA-Cache: the raw patches' cosine similarity.
    reusable: [B, N] bool, the patches the setting's cache reuses at this step. VLA-Cache: static patches
        minus the most important ones.
    """

    similarity: torch.Tensor | None = None
    reusable: torch.Tensor | None = None

    def check(self, batch: int, num_patches: int) -> None:
        for name, value, dtype in (("similarity", self.similarity, None), ("reusable", self.reusable, torch.bool)):
            if value is None:
                continue
            if tuple(value.shape) != (batch, num_patches) or (dtype is not None and value.dtype != dtype):
                kind = "bool " if dtype is torch.bool else ""
                raise ValueError(f"cues.{name} must be a {kind}[{batch}, {num_patches}] tensor (the pixels' batch, "
                                 f"N patches), got {value.dtype} {tuple(value.shape)}")


class SourceMasks(NamedTuple):
    """A mask source's answer for one non-keyframe step. Masks are [B, N] bool, True = recomputed."""

    recompute: dict[str, torch.Tensor]
    pixel_changed: dict[str, torch.Tensor] | None = None  # the pixel detector's masks, when it ran
    attention_topk: torch.Tensor | None = None  # the attention top-k, when it ran


class MaskSource(Protocol):
    """label: what the masks follow, for messages. reuse_setting: the inference setting (`InferenceSetting.kind`)
    whose own step must run this fusion, because the masks follow what that step does and measures; None: any
    TTF step runs it."""

    label: str
    reuse_setting: str | None

    def needs_attention(self, config: TTFConfig) -> bool:
        """Whether the caller must observe attention scores after each step."""

    def masks(
        self,
        config: TTFConfig,
        towers: Sequence[str],
        batch: int,
        pixels: Mapping[str, torch.Tensor] | torch.Tensor,
        previous_pixels: Mapping[str, torch.Tensor] | torch.Tensor | None,
        scores: torch.Tensor | None,
        topk: torch.Tensor | None,
        cues: StepCues | None,
    ) -> SourceMasks:
        """This non-keyframe step's masks. scores: [B, N], observed after the previous step (None if none
        were); topk: a top-k of those scores chosen over several cameras (`CameraFusion`), else None."""


class DetectorMasks:
    """TTF's own masks (the paper): pixel change and/or the attention top-k, combined by config.mode."""

    label = "TTF's pixel and attention detectors"
    reuse_setting = None

    def needs_attention(self, config: TTFConfig) -> bool:
        return config.uses_attention

    def masks(self, config, towers, batch, pixels, previous_pixels, scores, topk, cues) -> SourceMasks:
        pixel_changed = attention_topk = None
        if config.uses_pixels:
            pixel_changed = self._pixel_masks(config, towers, pixels, previous_pixels)
        if config.uses_attention:
            if scores is None:
                raise RuntimeError(
                    "TTF needs the previous step's attention scores, but none were observed; the model must "
                    "capture attention at the configured layer (no silent fallback to full recomputation)"
                )
            attention_topk = topk if topk is not None else topk_mask(scores, config.topk)
        recompute = {
            t: combine_masks(config.mode, None if pixel_changed is None else pixel_changed[t], attention_topk)
            for t in towers
        }
        return SourceMasks(recompute, pixel_changed, attention_topk)

    @staticmethod
    def _pixel_masks(config: TTFConfig, towers, pixels, previous) -> dict[str, torch.Tensor]:
        c = config
        if isinstance(pixels, torch.Tensor):
            shared = pixel_change_mask(pixels, previous, c.tau, c.patch_size, c.pixel_floor)
            return {t: shared for t in towers}
        return {t: pixel_change_mask(pixels[t], previous[t], c.tau, c.patch_size, c.pixel_floor) for t in towers}
