"""A policy is `act(image, instruction, unnorm_key) -> action` plus `reset()`; TTF state lives per policy."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Iterator, Protocol

import numpy as np
import torch

from .fusion import FusionStats, TemporalFusion, TTFConfig, parse_ttf
from .models.openvla.actions import ActionTokenizer, resolve_unnorm_key, unnormalize
from .models.openvla.checkpoint import Checkpoint
from .models.openvla.vision import TOWERS


class Policy(Protocol):
    def act(self, image, instruction: str, unnorm_key: str | None = None) -> np.ndarray: ...

    def reset(self) -> None: ...


@dataclass
class StepRecord:
    """What happened at one policy query (batch of one)."""

    step: int
    keyframe: bool
    action: np.ndarray
    token_ids: list[int]
    reused: dict[str, int]
    recompute: dict[str, list[int]]
    ms: float
    first_logits: torch.Tensor = field(repr=False)

    def to_json(self) -> dict:
        return {
            "step": self.step,
            "keyframe": self.keyframe,
            "action": [float(a) for a in self.action],
            "reused": dict(self.reused),
            "recompute": {t: list(v) for t, v in self.recompute.items()},
            "ms": round(self.ms, 3),
        }


class OpenVLAPolicy:
    """OpenVLA with optional TTF. Several policies can share one loaded checkpoint (same weights)."""

    def __init__(self, checkpoint: Checkpoint, ttf: TTFConfig | str | None = None, keep_history: bool = False):
        self.checkpoint = checkpoint
        self.model = checkpoint.model
        config = parse_ttf(ttf) if isinstance(ttf, str) else ttf
        self.fusion = TemporalFusion(config, keep_history=keep_history) if config is not None else None
        if self.fusion is not None:
            self.model.check_fusion(self.fusion)
        self.actions = ActionTokenizer(self.model.config.n_action_bins, vocab_base=self.model.config.pad_token_id)
        self._ttf_enabled = True
        self.step = 0
        self.last: StepRecord | None = None

    @property
    def ttf_config(self) -> TTFConfig | None:
        return None if self.fusion is None else self.fusion.config

    @property
    def stats(self) -> FusionStats:
        return self.fusion.stats if self.fusion is not None else FusionStats()

    def reset(self) -> None:
        """Start a new episode: the next query is step 0 (a keyframe)."""
        self.step = 0
        self.last = None
        if self.fusion is not None:
            self.fusion.reset()

    @contextlib.contextmanager
    def ttf_disabled(self) -> Iterator[None]:
        """Run the plain model for the calls inside; TTF state is left untouched by them."""
        previous, self._ttf_enabled = self._ttf_enabled, False
        try:
            yield
        finally:
            self._ttf_enabled = previous

    def act(self, image, instruction: str, unnorm_key: str | None = None) -> np.ndarray:
        start = time.perf_counter()
        stats = self.checkpoint.norm_stats[resolve_unnorm_key(self.checkpoint.norm_stats, unnorm_key)]
        input_ids = torch.tensor([self.checkpoint.tokenizer.prompt_ids(instruction)], device=self.model.device)
        processed = self.checkpoint.processor(image)
        fusion = self.fusion if self._ttf_enabled else None
        out = self.model.step(
            processed.pixel_values.to(self.model.device), input_ids, fusion=fusion, rgb=processed.rgb
        )
        token_ids = out.token_ids[0].tolist()
        action = unnormalize(self.actions.decode(token_ids), stats)
        n = self.model.num_patches
        if out.fusion is not None:
            recompute = {t: torch.nonzero(m[0]).flatten().tolist() for t, m in out.fusion.recompute.items()}
            keyframe = out.fusion.keyframe
        else:
            recompute = {t: list(range(n)) for t in TOWERS}
            keyframe = False
        self.last = StepRecord(
            step=self.step,
            keyframe=keyframe,
            action=action,
            token_ids=token_ids,
            reused={t: n - len(v) for t, v in recompute.items()},
            recompute=recompute,
            ms=(time.perf_counter() - start) * 1000.0,
            first_logits=out.first_logits[0].float().cpu(),
        )
        self.step += 1
        return action
