"""Per-episode TTF state: cached tokens, pixels and attention, the step counter, and statistics.

One `TemporalFusion` object is one episode stream (one robot, one session). Models receive it as an
argument and stay stateless; `reset()` starts a new episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import torch

from .config import TTFConfig
from .detectors import fuse_tokens, is_keyframe, rolling_refresh_mask
from .sources import DetectorMasks, MaskSource, StepCues


@dataclass
class FusionStep:
    """What TTF decided at one policy query. Masks are [B, N] bool, True = recomputed (fresh token)."""

    step: int
    is_keyframe: bool
    recompute: dict[str, torch.Tensor]
    pixel_changed: dict[str, torch.Tensor] | None = None
    attention_topk: torch.Tensor | None = None
    refreshed: torch.Tensor | None = None  # [B, N] the rolling refresh's patches (refresh="rolling" only)

    @property
    def reused(self) -> dict[str, int]:
        """Reused token slots per tower, summed over the batch."""
        return {tower: int((~mask).sum()) for tower, mask in self.recompute.items()}

    @property
    def slots(self) -> int:
        return sum(mask.numel() for mask in self.recompute.values())


@dataclass
class FusionStats:
    """Fusion rate as the reference reports it: reused slots / all slots, keyframes included (they reuse 0)."""

    queries: int = 0
    keyframes: int = 0
    reused_slots: int = 0
    total_slots: int = 0
    reused_per_tower: dict[str, int] = field(default_factory=dict)

    @property
    def fusion_rate(self) -> float:
        return self.reused_slots / self.total_slots if self.total_slots else 0.0

    def add(self, record: FusionStep) -> None:
        self.queries += 1
        self.keyframes += int(record.is_keyframe)
        self.total_slots += record.slots
        for tower, count in record.reused.items():
            self.reused_slots += count
            self.reused_per_tower[tower] = self.reused_per_tower.get(tower, 0) + count

    def __add__(self, other: "FusionStats") -> "FusionStats":
        towers = set(self.reused_per_tower) | set(other.reused_per_tower)
        return FusionStats(
            queries=self.queries + other.queries,
            keyframes=self.keyframes + other.keyframes,
            reused_slots=self.reused_slots + other.reused_slots,
            total_slots=self.total_slots + other.total_slots,
            reused_per_tower={t: self.reused_per_tower.get(t, 0) + other.reused_per_tower.get(t, 0) for t in sorted(towers)},
        )

    def to_dict(self) -> dict:
        return {
            "queries": self.queries,
            "keyframes": self.keyframes,
            "reused_slots": self.reused_slots,
            "total_slots": self.total_slots,
            "fusion_rate": self.fusion_rate,
            "reused_per_tower": dict(self.reused_per_tower),
        }


class TemporalFusion:
    """TTF for one episode stream over named token groups ("towers").

    Each step: `fuse(tokens, pixels, cues=None)` with the current frame's tokens; then, once the language
    model has run, `observe_attention(scores)` with the relevance scores the next step will use. `fuse` is
    two steps a caller may also take apart: `plan(pixels, towers, cues)` decides which patches are
    recomputed (from the pixels and the state alone, before any token exists, so a model can skip computing
    the others), and `apply(tokens, step, pixels)` fuses the tokens by that plan and ends the step.

    tokens: {tower: [B, N, D_tower]}. pixels: either {tower: [B, 3, H, W]} (one mask per tower, the
    reference) or a single [B, 3, H, W] tensor (one mask shared by all towers, the paper's equations).
    cues: what a reuse setting's step measured (`StepCues`), only for a source that states that setting.

    source: where a non-keyframe step's masks come from (`sources.MaskSource`); TTF's detectors by default.
    Keyframes, the refresh, the state and the statistics are the same whatever the source.
    """

    def __init__(self, config: TTFConfig, keep_history: bool = False, source: MaskSource | None = None):
        self.config = config
        self.keep_history = keep_history
        self.source: MaskSource = DetectorMasks() if source is None else source
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next step is step 0, a keyframe."""
        self.step = 0
        self._tokens: dict[str, torch.Tensor] | None = None
        self._pixels: dict[str, torch.Tensor] | torch.Tensor | None = None
        self._scores: torch.Tensor | None = None
        self._topk: torch.Tensor | None = None  # a top-k chosen over several cameras (CameraFusion), else None
        self.stats = FusionStats()
        self.history: list[FusionStep] = []
        self.last: FusionStep | None = None

    @property
    def next_is_keyframe(self) -> bool:
        c = self.config
        return is_keyframe(self.step, c.keyframe, self._tokens is not None, rolling=c.refresh == "rolling")

    @property
    def needs_attention(self) -> bool:
        """Whether the caller must pass attention scores after this step (costs one captured layer)."""
        return self.source.needs_attention(self.config)

    @property
    def reuse_setting(self) -> str | None:
        """The inference setting whose own step must run this fusion (its mask source says so), or None:
        plain TTF, which any model step runs."""
        return self.source.reuse_setting

    def fuse(
        self,
        tokens: Mapping[str, torch.Tensor],
        pixels: Mapping[str, torch.Tensor] | torch.Tensor,
        cues: StepCues | None = None,
    ) -> tuple[dict[str, torch.Tensor], FusionStep]:
        step = self.plan(pixels, list(tokens), cues)
        return self.apply(tokens, step, pixels), step

    def plan(
        self, pixels: Mapping[str, torch.Tensor] | torch.Tensor, towers: Sequence[str], cues: StepCues | None = None
    ) -> FusionStep:
        """This step's recompute masks ([B, N] bool per tower, True = fresh token), from the current
        pixels (and cues), the previous step's pixels and attention scores, by the mask source. Changes no
        state."""
        batch, device = self._check_pixels(pixels, towers)
        if cues is not None:
            if self.reuse_setting is None:
                raise ValueError(f"cues are what a reuse setting's step measures, for a mask source that follows it; "
                                 f"this fusion's masks come from {self.source.label}, which reads none")
            cues.check(batch, self.config.num_patches)
        if self.next_is_keyframe:
            recompute = {t: torch.ones(batch, self.config.num_patches, dtype=torch.bool, device=device) for t in towers}
            return FusionStep(self.step, True, recompute)
        masks = self.source.masks(self.config, towers, batch, pixels, self._pixels, self._scores, self._topk, cues)
        recompute, refreshed = self._refresh(masks.recompute, batch, device)
        return FusionStep(self.step, False, recompute, masks.pixel_changed, masks.attention_topk, refreshed)

    def _refresh(self, recompute: dict[str, torch.Tensor], batch: int, device) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """A non-keyframe step's masks with the rolling refresh's patches added (unchanged otherwise)."""
        c = self.config
        if c.refresh != "rolling":
            return recompute, None
        refreshed = rolling_refresh_mask(self.step, c.keyframe, batch, c.num_patches, device)
        return {t: mask | refreshed for t, mask in recompute.items()}, refreshed

    def apply(
        self, tokens: Mapping[str, torch.Tensor], step: FusionStep, pixels: Mapping[str, torch.Tensor] | torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Fuse `tokens` by `step` (this step's `plan`): the fresh token where recompute, else the previous
        fused one. The fused tokens and `pixels` become the previous ones; the step is counted."""
        if step.step != self.step or set(step.recompute) != set(tokens):
            raise ValueError(f"the plan is for step {step.step} and towers {sorted(step.recompute)}; this is step "
                             f"{self.step} with towers {sorted(tokens)}: plan and apply one step at a time")
        self._check_tokens(tokens, step)
        if step.is_keyframe:
            fused = dict(tokens)
        else:
            fused = {t: fuse_tokens(x, self._tokens[t], step.recompute[t]) for t, x in tokens.items()}
        self._commit(step, fused, dict(pixels) if isinstance(pixels, Mapping) else pixels)
        return fused

    def _commit(self, record: FusionStep, fused: dict[str, torch.Tensor], pixels=None) -> None:
        """End a step: its fused tokens (and pixels) become the previous ones; the step is counted."""
        self._tokens = fused
        self._pixels = pixels
        self._scores = self._topk = None  # scores are valid for one step only
        self.step += 1
        self.stats.add(record)
        self.last = record
        if self.keep_history:
            self.history.append(record)

    def observe_attention(self, scores: torch.Tensor, topk: torch.Tensor | None = None) -> None:
        """Relevance scores [B, N] from this step's forward pass, used by the next step's top-k. `topk` [B, N]
        bool: that top-k, chosen by the caller over several cameras at once (`CameraFusion`'s joint scope)."""
        n = self.config.num_patches
        if scores.dim() != 2 or scores.shape[1] != n:
            raise ValueError(f"attention scores must be [B, {n}], got shape {tuple(scores.shape)}")
        if topk is not None and (topk.shape != scores.shape or topk.dtype != torch.bool):
            raise ValueError(f"a given top-k must be a bool mask shaped like the scores {tuple(scores.shape)}, "
                             f"got {topk.dtype} {tuple(topk.shape)}")
        self._scores = scores.detach()
        self._topk = topk

    def _check_pixels(self, pixels, towers) -> tuple[int, torch.device]:
        if not towers:
            raise ValueError("tokens must name at least one tower")
        if isinstance(pixels, Mapping):
            if set(pixels) != set(towers):
                raise ValueError(f"pixels name towers {sorted(pixels)}, tokens name {sorted(towers)}")
            views = list(pixels.values())
        else:
            views = [pixels]
        batch = views[0].shape[0] if views[0].dim() == 4 else None
        for view in views:
            if view.dim() != 4 or view.shape[0] != batch or view.shape[1] != 3:
                raise ValueError(f"pixels must be [B, 3, H, W] with one batch size, got shape {tuple(view.shape)}")
        if self._tokens is not None:
            previous = next(iter(self._tokens.values()))
            if previous.shape[0] != batch or set(self._tokens) != set(towers):
                raise ValueError("batch size or towers changed within an episode; call reset() first")
            if isinstance(pixels, Mapping) != isinstance(self._pixels, Mapping):
                raise ValueError("pixels switched between per-tower and shared within an episode; call reset() first")
        return batch, views[0].device

    def _check_tokens(self, tokens, step: FusionStep) -> None:
        n = self.config.num_patches
        batch = next(iter(step.recompute.values())).shape[0]
        for tower, x in tokens.items():
            if x.dim() != 3 or x.shape[1] != n:
                raise ValueError(f"tokens[{tower!r}] must be [B, {n}, D], got shape {tuple(x.shape)}")
            if x.shape[0] != batch:
                raise ValueError(f"tokens[{tower!r}] has batch {x.shape[0]}, the pixels batch {batch}")
