"""Measured FLOPs and phase times of one policy step, cheap enough to leave on.

A `Meter` counts the floating-point operations of the matmuls a step actually executes (2 per
multiply-accumulate, the convention of ``torch.utils.flop_counter``), split by phase (``vision``,
``projector``, ``prefill``, ``probe``, ``decode``; OFT's action ``head``; pi0's denoising ``suffix``), and the wall
time of each phase.
Counting is integer arithmetic on the shapes of each call; nothing is traced:

- our Llama decoder calls `add` itself (projections, attention, lm_head, the attention probes);
- the timm towers and the projector get forward hooks (`install_hooks`) on their ``nn.Linear``,
  ``nn.Conv2d`` and attention modules, which read the call's shapes;
- code that runs attention outside those modules (the towers' K/V reuse loop) calls `add` itself.

Attention counts the full query x key rectangle for Q K^T and P V, causal or not, as
``FlopCounterMode`` does. A meter is active for the current context only (`metering`), so two
policies sharing one model never count into each other's meter.
"""

from __future__ import annotations

import contextlib
import time
from contextvars import ContextVar
from typing import Iterator

import torch
from torch import nn

PHASES = ("vision", "projector", "prefill", "probe", "decode", "head", "suffix")

_ACTIVE: ContextVar["Meter | None"] = ContextVar("ttf_vla_meter", default=None)


class Meter:
    """FLOPs and milliseconds per phase of one step. ``sync`` waits for CUDA at phase boundaries
    (honest phase times on a GPU, at the price of a synchronisation)."""

    def __init__(self, sync: bool = False):
        self.flops: dict[str, int] = {}
        self.ms: dict[str, float] = {}
        self.current = "other"
        self.sync = sync

    def add(self, flops: int, phase: str | None = None) -> None:
        key = phase or self.current
        self.flops[key] = self.flops.get(key, 0) + int(flops)

    @property
    def total(self) -> int:
        return sum(self.flops.values())

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        previous, self.current = self.current, name
        self._wait()
        start = time.perf_counter()
        try:
            yield
        finally:
            self._wait()
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - start) * 1000.0
            self.current = previous

    def _wait(self) -> None:
        if self.sync and torch.cuda.is_available() and torch.cuda.is_initialized():
            torch.cuda.synchronize()


def active() -> Meter | None:
    return _ACTIVE.get()


@contextlib.contextmanager
def metering(meter: Meter) -> Iterator[Meter]:
    """Make `meter` the one that counts in this context, for the duration of the block."""
    token = _ACTIVE.set(meter)
    try:
        yield meter
    finally:
        _ACTIVE.reset(token)


def phase(name: str):
    """`with phase("prefill"):` on the active meter; does nothing when none is active."""
    meter = _ACTIVE.get()
    return meter.phase(name) if meter is not None else contextlib.nullcontext()


def add(flops: int, phase: str | None = None) -> None:
    meter = _ACTIVE.get()
    if meter is not None:
        meter.add(flops, phase)


def attention_flops(batch: int, heads: int, queries: int, keys: int, head_dim: int) -> int:
    """Q K^T plus P V over the full queries x keys rectangle."""
    return 4 * batch * heads * queries * keys * head_dim


def linear_flops(rows: int, weight: torch.Tensor) -> int:
    """`rows` inputs through a [out, in] weight."""
    return 2 * rows * weight.numel()


# --- forward hooks for modules we do not write ourselves (timm towers, the projector) -------------


def _linear_hook(module: nn.Linear, args, output) -> None:
    meter = _ACTIVE.get()
    if meter is not None:
        meter.add(2 * args[0].numel() * module.out_features)


def _conv_hook(module: nn.Conv2d, args, output) -> None:
    meter = _ACTIVE.get()
    if meter is not None:
        kh, kw = module.kernel_size
        meter.add(2 * output.numel() * (module.in_channels // module.groups) * kh * kw)


def _self_attention_hook(module: nn.Module, args, output) -> None:
    meter = _ACTIVE.get()
    if meter is not None:
        b, n, _ = args[0].shape
        meter.add(attention_flops(b, module.num_heads, n, n, module.head_dim))


def is_self_attention(module: nn.Module) -> bool:
    """A timm-style self-attention module: fused qkv projection, then attention inside forward."""
    return isinstance(getattr(module, "qkv", None), nn.Linear) and hasattr(module, "num_heads") and hasattr(module, "head_dim")


def install_hooks(module: nn.Module) -> None:
    """Count every Linear, Conv2d and timm self-attention call inside `module` (once per module)."""
    for sub in module.modules():
        if getattr(sub, "_ttf_vla_flop_hook", False):
            continue
        if isinstance(sub, nn.Linear):
            sub.register_forward_hook(_linear_hook)
        elif isinstance(sub, nn.Conv2d):
            sub.register_forward_hook(_conv_hook)
        elif is_self_attention(sub):
            sub.register_forward_hook(_self_attention_hook)
        else:
            continue
        sub._ttf_vla_flop_hook = True
