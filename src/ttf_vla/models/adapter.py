"""The contract between TTF and a model family: its touch points, typed, and the step that runs them.

TTF itself (`ttf_vla.fusion`) knows no model: each query it decides, per patch, whether to keep the previous
(fused) token, from the pixels behind each patch and one layer's attention. A family supports it with one
adapter (`models/<family>/adapter.py`) that answers three questions for its model:

1. **The vision tokens before the projector** (`vision_tokens`) and **the pixels each mask compares**
   (`fusion_pixels`), in the form its TTF state takes: `TemporalFusion` one camera's {group: [B, N, D]},
   `CameraFusion` {camera: {group: [B, N, D]}}.
2. **One layer's attention as relevance** (`attention_capture`: that layer's probabilities recorded beside the
   fast kernel; `relevance`: one score per patch from the rows that say what matters, the prompt's).
3. **The decoder over some positions** (`decoder_rows`, `KVReuseAdapter`): the rows that must be computed, at
   their true positions, the others' K/V read from an earlier query's cache. Only a K/V-reuse path needs it.

The model's own class runs its step from these (a batch of one is a batch): `fuse_streams` fuses each episode
stream's row against that stream's state, the model runs its forward once for the batch, and `observe_streams`
hands each stream its own relevance rows. `check_streams` refuses what cannot share a forward.
"""

from __future__ import annotations

from typing import Any, Generic, Mapping, Protocol, Sequence, TypeVar

import torch

from ..fusion import TTFConfig

Inputs = TypeVar("Inputs", contravariant=True)
Tokens = Any  # {group: [B, N, D]} or {camera: {group: [B, N, D]}}: what the family's TTF state fuses


class TTFState(Protocol):
    """One episode stream's TTF state (`fusion.TemporalFusion` or `fusion.CameraFusion`)."""

    config: TTFConfig

    @property
    def needs_attention(self) -> bool: ...

    def fuse(self, tokens: Tokens, pixels: Any) -> tuple[Tokens, Any]: ...

    def observe_attention(self, scores: Any) -> None: ...


class TTFAdapter(Protocol, Generic[Inputs]):
    """TTF's touch points on one family's model, for that family's step inputs."""

    def vision_tokens(self, inputs: Inputs) -> Tokens:
        """1: the batch's vision tokens before the projector."""

    def fusion_pixels(self, config: TTFConfig, inputs: Inputs, row: int) -> Any:
        """1: what stream `row`'s masks compare, as its TTF state takes them ([1, ...] tensors)."""

    def attention_capture(self, layer: int, inputs: Inputs) -> Any:
        """2: a capture of decoder `layer`'s probabilities for the rows `relevance` reads."""

    def relevance(self, probs: torch.Tensor, inputs: Inputs, row: int, config: TTFConfig) -> Any:
        """2: stream `row`'s relevance per patch ([1, N] per camera) from the captured probabilities."""


class KVReuseAdapter(TTFAdapter[Inputs], Protocol):
    """A family with a K/V-reuse path (ttf-kqv) also answers touch point 3."""

    def decoder_rows(self, tokens: Tokens, inputs: Inputs, skipped: torch.Tensor | None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """3: the decoder's input rows and their positions, all or all but the sequence positions `skipped`."""


def check_streams(fusions: Sequence[TTFState | None], batch: int) -> int | None:
    """The attention layer the batch's streams read (None: none reads one); a clear error when the streams
    cannot share one forward (a state twice, several layers) or do not match the batch."""
    if len(fusions) != batch:
        raise ValueError(f"a batch of {batch} needs {batch} TTF states (None for a stream without TTF), got {len(fusions)}")
    live = [f for f in fusions if f is not None]
    if len({id(f) for f in live}) != len(live):
        raise ValueError("one TTF state appears twice in the batch: each stream needs its own")
    layers = {f.config.attention_layer for f in live if f.needs_attention}
    if len(layers) > 1:
        raise ValueError(f"streams batched together must read one attention layer, got layers {sorted(layers)}")
    return layers.pop() if layers else None


def _rows(tokens: Tokens, row: int) -> Tokens:
    if isinstance(tokens, Mapping):
        return {name: _rows(value, row) for name, value in tokens.items()}
    return tokens[row : row + 1]


def _stack(rows: list[Tokens]) -> Tokens:
    if isinstance(rows[0], Mapping):
        return {name: _stack([r[name] for r in rows]) for name in rows[0]}
    return rows[0] if len(rows) == 1 else torch.cat(rows)


def fuse_streams(adapter: TTFAdapter, inputs, tokens: Tokens, fusions: Sequence[TTFState | None]
                 ) -> tuple[Tokens, list[Any]]:
    """Each stream's row of `tokens` fused by its own TTF state (rows without one pass unchanged); the batch
    of fused tokens and each stream's record (its FusionStep, or one per camera; None without TTF)."""
    if all(f is None for f in fusions):
        return tokens, [None] * len(fusions)
    rows, records = [], []
    for row, fusion in enumerate(fusions):
        own = _rows(tokens, row)
        record = None
        if fusion is not None:
            own, record = fusion.fuse(own, adapter.fusion_pixels(fusion.config, inputs, row))
        rows.append(own)
        records.append(record)
    return _stack(rows), records


def observe_streams(adapter: TTFAdapter, inputs, capture, fusions: Sequence[TTFState | None]) -> None:
    """Each stream that reads attention gets its own rows' relevance, for its next query's top-k."""
    if capture is None:
        return
    for row, fusion in enumerate(fusions):
        if fusion is not None and fusion.needs_attention:
            fusion.observe_attention(adapter.relevance(capture.probs, inputs, row, fusion.config))


