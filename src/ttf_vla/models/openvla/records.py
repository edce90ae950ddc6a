"""OpenVLA's sequence layout and what one model step returns (a leaf: imports only torch)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

VISION_START = 1  # the sequence: [BOS] + vision patches + the prompt tokens after BOS


@dataclass
class ReuseStep:
    """What VLA-Cache or ttf-kqv reused at one step (batch of one)."""

    drops: dict[int, list[int]]  # layer -> sequence positions not computed from that layer on
    prefill_rows: int  # rows that entered the decoder's first layer
    sequence: int  # prefill length S
    tower_rows: dict[str, int] | None = None  # rows each tower computed (reuse_towers only)
    schedule: list[float] | None = None  # VLA-Cache's per-layer reuse ratios used at this step

    @property
    def kv_positions(self) -> list[int]:
        """Positions whose K/V came from the previous step at one layer or more."""
        return sorted(set().union(*self.drops.values())) if self.drops else []


@dataclass
class StepOutput:
    """What the model returns at one step: its tokens and the two decisions behind them (TTF's FusionStep,
    the reuse's ReuseStep). The policy turns it into a QueryRecord (policies.base: actions, timings, FLOPs, JSON)."""

    token_ids: torch.Tensor  # [B, 7] generated action tokens
    first_logits: torch.Tensor  # [B, vocab] logits that chose the first action token
    fusion: Any  # the ttf_vla.fusion.FusionStep of this step (None with TTF off)
    reuse: ReuseStep | None = None  # what VLA-Cache / ttf-kqv reused (None without reuse)
