"""Gemma decoders in plain PyTorch, and pi0's joint layer over two of them (PaliGemma's and the action expert's).

Module and parameter names mirror Hugging Face's `GemmaModel` (``layers.i.self_attn.q_proj``, ``input_layernorm``,
``mlp.gate_proj``, ``norm``), so the checkpoint's names map by prefix. Gemma differs from our Llama in: RMSNorm
scales by (1 + w), the MLP gate is tanh-approximated GELU, and (here) multi-query attention, 8 heads over 1 K/V head.

pi0 runs the two decoders layer by layer together: each expert applies its own norms, projections and MLP to its
own tokens, and one attention runs over the concatenation of both experts' tokens (SPEC 15). Masks are boolean
[B, Q, K] (True = attend), made additive with a large finite negative (openpi's value), so a row with nothing to
attend to (a padded position) stays finite instead of turning to NaN. Positions are per batch row ([B, S]):
cumsum(pad mask) - 1, so they differ between rows with different padding.

pi0.5's action expert replaces each RMSNorm's (1 + w) by an adaptive one (`AdaptiveRMSNorm`), conditioned on the
time embedding: its `dense` maps the condition to (scale, shift, gate); the norm returns x_hat * (1 + scale) + shift,
and the residual it opens adds its branch times the gate (openpi's `_gated_residual`). The final norm is adaptive too
(its gate unused).

Every nn.Linear is counted by the model's FLOP hooks (`flops.install_hooks`); attention, which runs here, reports
itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ...measure import flops
from ..openvla.llama import rotate_half
from .config import GemmaSize

MASK_VALUE = -2.3819763e38  # openpi's; finite, so fully masked rows stay finite


class GemmaRMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(dim))  # Gemma stores w and scales by 1 + w
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return (h * (1.0 + self.weight.float())).to(x.dtype)


class AdaptiveRMSNorm(nn.Module):
    """pi0.5's norm (openpi's `RMSNorm` given a `cond`): no weight of its own; `dense` (cond -> 3 * dim) gives scale,
    shift and gate, in that order along the last axis."""

    def __init__(self, dim: int, cond_dim: int, eps: float) -> None:
        super().__init__()
        self.dense = nn.Linear(cond_dim, 3 * dim)
        self.eps = eps

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, S, dim], cond [B, cond_dim] -> (normed x in x's dtype, gate [B, 1, dim] in x's dtype)."""
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        scale, shift, gate = self.dense(cond.to(self.dense.weight.dtype))[:, None].chunk(3, dim=-1)
        return (h * (1.0 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def norm_and_gate(norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A plain norm's output and no gate, or an adaptive one's output and gate (it needs its condition)."""
    if isinstance(norm, AdaptiveRMSNorm):
        if cond is None:
            raise ValueError("pi0.5's adaptive norms need the time condition: pass conds= for the action expert")
        return norm(x, cond)
    return norm(x), None


def gated(residual: torch.Tensor, branch: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    return residual + branch if gate is None else residual + branch * gate


class GemmaMLP(nn.Module):
    def __init__(self, size: GemmaSize) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(size.width, size.mlp_dim, bias=False)
        self.up_proj = nn.Linear(size.width, size.mlp_dim, bias=False)
        self.down_proj = nn.Linear(size.mlp_dim, size.width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaAttention(nn.Module):
    """The projections only: the attention itself spans both experts (`joint_layer`)."""

    def __init__(self, size: GemmaSize) -> None:
        super().__init__()
        self.q_proj = nn.Linear(size.width, size.num_heads * size.head_dim, bias=False)
        self.k_proj = nn.Linear(size.width, size.num_kv_heads * size.head_dim, bias=False)
        self.v_proj = nn.Linear(size.width, size.num_kv_heads * size.head_dim, bias=False)
        self.o_proj = nn.Linear(size.num_heads * size.head_dim, size.width, bias=False)


def rms_norm(width: int, eps: float, cond_dim: int | None) -> nn.Module:
    return GemmaRMSNorm(width, eps) if cond_dim is None else AdaptiveRMSNorm(width, cond_dim, eps)


class GemmaLayer(nn.Module):
    def __init__(self, size: GemmaSize, eps: float, cond_dim: int | None = None) -> None:
        super().__init__()
        self.input_layernorm = rms_norm(size.width, eps, cond_dim)
        self.self_attn = GemmaAttention(size)
        self.post_attention_layernorm = rms_norm(size.width, eps, cond_dim)
        self.mlp = GemmaMLP(size)


class GemmaStack(nn.Module):
    """One expert: its layers and final norm (and, for PaliGemma's, the token embedding). cond_dim: adaptive norms
    of that condition width (pi0.5's action expert)."""

    def __init__(self, size: GemmaSize, eps: float, vocab_size: int | None = None, cond_dim: int | None = None) -> None:
        super().__init__()
        self.size = size
        if vocab_size is not None:
            self.embed_tokens = nn.Embedding(vocab_size, size.width)
        self.layers = nn.ModuleList(GemmaLayer(size, eps, cond_dim) for _ in range(size.depth))
        self.norm = rms_norm(size.width, eps, cond_dim)


class PrefixCache:
    """Each layer's K/V of the prefix ([B, kv_heads, P, head_dim]), written once per query (K/V reuse: updated in
    place at the rows it ran, `kv_reuse.py`), read by every denoising step."""

    def __init__(self) -> None:
        self.k: list[torch.Tensor] = []
        self.v: list[torch.Tensor] = []


@dataclass
class PrefixCapture:
    """Request fp32 softmax probabilities [B, heads, R, K] of one layer for the query rows `rows` (indices into the
    sequence the layer runs: the prompt's positions of the prefix). A side computation: outputs come from SDPA."""

    layer: int
    rows: slice
    probs: torch.Tensor | None = field(default=None, repr=False)

    def observe(self, layer_idx: int, q: torch.Tensor, k: torch.Tensor, additive_mask: torch.Tensor, scale: float) -> None:
        if layer_idx != self.layer:
            return
        q = q[:, :, self.rows]
        b, h, r, d = q.shape
        flops.add(flops.attention_flops(b, h, r, k.shape[2], d) // 2, phase="probe")  # Q K^T only
        scores = torch.matmul(q.float(), k.float().transpose(-1, -2)) * scale + additive_mask[:, :, self.rows].float()
        self.probs = scores.softmax(dim=-1)


def rope_tables(positions: torch.Tensor, head_dim: int, theta: float, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin [B, 1, S, head_dim] for positions [B, S], computed in fp32 as HF does, then cast."""
    exponent = torch.arange(0, head_dim, 2, device=positions.device).float() / head_dim
    freqs = positions.float()[..., None] * (1.0 / theta ** exponent)
    emb = torch.cat((freqs, freqs), dim=-1)[:, None]
    return emb.cos().to(dtype), emb.sin().to(dtype)


def attention_mask_2d(pad: torch.Tensor, ar: torch.Tensor) -> torch.Tensor:
    """big_vision's rule (SPEC 15): a token sees every valid token whose cumulative `ar` is <= its own.
    pad [B, S] bool, ar [B, S] int -> [B, S, S] bool."""
    cumsum = torch.cumsum(ar, dim=1)
    return (cumsum[:, None, :] <= cumsum[:, :, None]) & pad[:, None, :] & pad[:, :, None]


def joint_layers(stacks: Sequence[GemmaStack], hiddens: Sequence[torch.Tensor | None], positions: torch.Tensor,
                 mask: torch.Tensor, rope_theta: float, cache: PrefixCache | None = None, write_cache: bool = False,
                 capture: PrefixCapture | None = None, outputs: bool = True,
                 conds: Sequence[torch.Tensor | None] | None = None, cache_rows: torch.Tensor | None = None
                 ) -> list[torch.Tensor | None]:
    """Run every layer of the experts whose `hiddens` are given (None: that expert has no tokens in this pass) and
    return each one's final normed hidden states. The rows are the given experts' tokens in order; `positions`
    [B, S] and `mask` [B, S, K] bool are theirs, K = the cached prefix (when reading `cache`) + S.

    write_cache: store each layer's K/V of these rows in `cache` (the prefix pass); otherwise, with a cache, the
    rows attend to the cached K/V before their own (the suffix pass). outputs=False (a prefix pass whose hidden
    states nobody reads, only its K/V): the last layer stops at its K/V (and the capture's probabilities), and
    None is returned for every expert. conds: per expert, the condition [B, cond_dim] of its adaptive norms (pi0.5's
    time embedding for the action expert), None for plain norms.

    cache_rows [S] (with write_cache; K/V reuse): the rows' slots in a cache an earlier prefix pass filled. Their
    K/V overwrite those slots, every other slot keeps the earlier pass's, and the rows attend to the whole cache
    (`mask` [B, S, slots])."""
    present = [(i, h) for i, h in enumerate(hiddens) if h is not None]
    if not present:
        raise ValueError("joint_layers needs the tokens of at least one expert")
    conds = [None] * len(hiddens) if conds is None else list(conds)
    if len(conds) != len(hiddens):
        raise ValueError(f"conds must give one condition (or None) per expert ({len(hiddens)}), got {len(conds)}")
    cond_of = [conds[i] for i, _ in present]
    size = stacks[present[0][0]].size
    b, s = positions.shape
    dtype = present[0][1].dtype
    cos, sin = rope_tables(positions, size.head_dim, rope_theta, dtype)
    additive = torch.where(mask, 0.0, MASK_VALUE).to(dtype)[:, None]  # [B, 1, S, K]
    reading = cache is not None and not write_cache
    if reading and len(cache.k) != size.depth:
        raise ValueError(f"the prefix cache holds {len(cache.k)} layers, the decoder has {size.depth}: run the prefix first")
    updating = cache_rows is not None
    if updating:
        if not write_cache or cache is None or len(cache.k) != size.depth:
            raise ValueError("cache_rows updates a filled prefix cache in place: pass it with write_cache=True and the "
                             "cache of an earlier prefix pass")
        if cache_rows.shape != (s,) or cache.k[0].shape[2] != mask.shape[-1]:
            raise ValueError(f"cache_rows must name one slot per row ({s}) of a cache of {mask.shape[-1]} slots, got "
                             f"{tuple(cache_rows.shape)} rows and {cache.k[0].shape[2]} slots")
    elif write_cache and cache is not None:
        cache.k, cache.v = [], []
    if not outputs and not write_cache:
        raise ValueError("outputs=False skips what only the K/V cache does not need: it needs write_cache=True")
    heads, kv_heads, head_dim = size.num_heads, size.num_kv_heads, size.head_dim
    scale = head_dim ** -0.5
    states = [h for _, h in present]
    lengths = [h.shape[1] for h in states]
    for layer_idx in range(size.depth):
        layers = [stacks[i].layers[layer_idx] for i, _ in present]
        normed, gates = zip(*(norm_and_gate(layer.input_layernorm, h, c) for layer, h, c in zip(layers, states, cond_of)))
        kv_only = not outputs and layer_idx == size.depth - 1  # nobody reads this layer's output, only its K/V
        wants_q = not kv_only or (capture is not None and capture.layer == layer_idx)
        k = torch.cat([layer.self_attn.k_proj(x).view(b, -1, kv_heads, head_dim) for layer, x in zip(layers, normed)], 1)
        v = torch.cat([layer.self_attn.v_proj(x).view(b, -1, kv_heads, head_dim) for layer, x in zip(layers, normed)], 1)
        k, v = k.transpose(1, 2), v.transpose(1, 2)
        k = k * cos + rotate_half(k) * sin
        if wants_q:
            q = torch.cat([layer.self_attn.q_proj(x).view(b, -1, heads, head_dim) for layer, x in zip(layers, normed)], 1)
            q = q.transpose(1, 2)
            q = q * cos + rotate_half(q) * sin
        if updating:  # the rows' new K/V into their slots; the skipped slots keep the earlier query's
            cache.k[layer_idx][:, :, cache_rows] = k
            cache.v[layer_idx][:, :, cache_rows] = v
            k, v = cache.k[layer_idx], cache.v[layer_idx]
        elif write_cache and cache is not None:
            cache.k.append(k)
            cache.v.append(v)
        elif reading:
            k = torch.cat([cache.k[layer_idx], k], dim=2)
            v = torch.cat([cache.v[layer_idx], v], dim=2)
        if k.shape[2] != additive.shape[-1]:
            raise ValueError(f"the mask has {additive.shape[-1]} key columns, the layer {k.shape[2]} keys")
        if kv_heads != heads:  # multi-query: each K/V head serves heads / kv_heads query heads
            k = k.repeat_interleave(heads // kv_heads, dim=1)
            v = v.repeat_interleave(heads // kv_heads, dim=1)
        if kv_only:
            if wants_q:
                capture.observe(layer_idx, q, k, additive, scale)
            return [None] * len(hiddens)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=additive, scale=scale)
        flops.add(flops.attention_flops(b, heads, s, k.shape[2], head_dim))
        if capture is not None:
            capture.observe(layer_idx, q, k, additive, scale)
        out = out.transpose(1, 2).reshape(b, s, heads * head_dim)
        new_states = []
        for layer, h, part, gate, c in zip(layers, states, out.split(lengths, dim=1), gates, cond_of):
            h = gated(h, layer.self_attn.o_proj(part), gate)
            x, gate = norm_and_gate(layer.post_attention_layernorm, h, c)
            new_states.append(gated(h, layer.mlp(x), gate))
        states = new_states
    result: list[torch.Tensor | None] = [None] * len(hiddens)
    for (i, _), h, c in zip(present, states, cond_of):
        result[i] = norm_and_gate(stacks[i].norm, h, c)[0]
    return result
