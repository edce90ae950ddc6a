"""Llama-2 decoder in plain PyTorch (gpt-fast style): OpenVLA's language backbone.

Module and parameter names mirror Hugging Face's ``LlamaForCausalLM`` so checkpoints load
unchanged. Every row carries its absolute position, and the KV cache stores a position's K/V
at slot ``position``: a forward may therefore recompute any subset of positions against an
earlier cache (VLA-Cache / token fusion) and still see the K/V of the rows it left out.

Every matmul reports its FLOPs to the active `ttf_vla.measure.flops.Meter` (integer arithmetic on shapes;
nothing when no meter is active).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal, Mapping, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ...measure import flops

LogitsFor = Literal["all", "last"] | None


@dataclass
class LlamaConfig:
    vocab_size: int = 32064
    hidden_size: int = 4096
    intermediate_size: int = 11008
    num_hidden_layers: int = 32
    num_attention_heads: int = 32
    num_key_value_heads: int = 32
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    max_position_embeddings: int = 2048

    def __post_init__(self) -> None:
        for name in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                     "num_attention_heads", "num_key_value_heads", "max_position_embeddings"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"LlamaConfig.{name} must be a positive int, got {value!r}")
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"hidden_size ({self.hidden_size}) must be divisible by "
                             f"num_attention_heads ({self.num_attention_heads})")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(f"num_attention_heads ({self.num_attention_heads}) must be "
                             f"divisible by num_key_value_heads ({self.num_key_value_heads})")
        if self.head_dim % 2:
            raise ValueError(f"head_dim ({self.head_dim}) must be even for rotary embeddings")
        if not self.rms_norm_eps > 0 or not self.rope_theta > 0:
            raise ValueError("rms_norm_eps and rope_theta must be positive")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LlamaConfig:
        """Build from a HF-style ``text_config`` dict (transformers v4 or v5). Unknown keys are
        ignored; known settings this implementation lacks raise rather than load wrongly."""
        d = dict(d)
        for rope in (d.get("rope_parameters") or {}, d.get("rope_scaling") or {}):
            if rope.get("rope_type", rope.get("type", "default")) != "default":
                raise NotImplementedError(f"only default RoPE is supported, got {rope}")
            if d.get("rope_theta") is None and "rope_theta" in rope:  # v5 nests it here
                d["rope_theta"] = rope["rope_theta"]
        unsupported = {"hidden_act": "silu", "attention_bias": False, "mlp_bias": False,
                       "tie_word_embeddings": False, "pretraining_tp": 1}
        for key, ok in unsupported.items():
            if d.get(key, ok) != ok:
                raise ValueError(f"unsupported {key}={d[key]!r} (expected {ok!r})")
        if d.get("num_key_value_heads") is None and "num_attention_heads" in d:
            d["num_key_value_heads"] = d["num_attention_heads"]  # HF: None means plain MHA
        names = {f.name for f in fields(cls)}
        config = cls(**{k: v for k, v in d.items() if k in names and v is not None})
        if d.get("head_dim") not in (None, config.head_dim):
            raise ValueError(f"head_dim {d['head_dim']} != hidden_size / num_attention_heads")
        return config

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class KVCache:
    """Preallocated per-layer K/V of shape [B, num_kv_heads, capacity, head_dim].

    Position p lives in slot p. ``length`` is one past the highest position written. Slots are
    not masked by ``length``: a query at p attends to slots 0..p, so the caller must have written
    every position below p (by this or an earlier forward) before querying p.
    """

    def __init__(self, num_layers: int, batch_size: int, num_kv_heads: int, head_dim: int,
                 capacity: int, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        if capacity <= 0:
            raise ValueError(f"KVCache capacity must be positive, got {capacity}")
        shape = (batch_size, num_kv_heads, capacity, head_dim)
        self.k = [torch.zeros(shape, dtype=dtype, device=device) for _ in range(num_layers)]
        self.v = [torch.zeros(shape, dtype=dtype, device=device) for _ in range(num_layers)]
        self.capacity = capacity
        self.batch_size = batch_size
        self.length = 0

    @classmethod
    def for_config(cls, config: LlamaConfig, batch_size: int, capacity: int,
                   dtype: torch.dtype = torch.float32,
                   device: torch.device | str | None = None) -> KVCache:
        return cls(config.num_hidden_layers, batch_size, config.num_key_value_heads,
                   config.head_dim, capacity, dtype, device)

    def check_end(self, end: int) -> None:
        if end > self.capacity:
            raise ValueError(f"position {end - 1} exceeds KV cache capacity {self.capacity}")

    def update(self, layer_idx: int, positions: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
               end: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Write rows at their positions ([S], or [B, S] for a position per batch row); return the layer's
        K/V for slots 0..end-1 (``end`` = last position + 1, passed in so no device sync is needed per layer)."""
        self.check_end(end)
        if positions.ndim == 1:
            self.k[layer_idx].index_copy_(2, positions, k.to(self.k[layer_idx].dtype))
            self.v[layer_idx].index_copy_(2, positions, v.to(self.v[layer_idx].dtype))
        else:
            slots = positions[:, None, :, None].expand(-1, k.shape[1], -1, k.shape[3])
            self.k[layer_idx].scatter_(2, slots, k.to(self.k[layer_idx].dtype))
            self.v[layer_idx].scatter_(2, slots, v.to(self.v[layer_idx].dtype))
        self.length = max(self.length, end)
        return self.k[layer_idx][:, :, :end], self.v[layer_idx][:, :, :end]

    def crop(self, length: int) -> None:
        """Forget positions >= length (bookkeeping only; they must be rewritten before use)."""
        if length < 0:
            raise ValueError(f"crop length must be >= 0, got {length}")
        self.length = min(self.length, length)


def attention_probs(q: torch.Tensor, k: torch.Tensor, query_positions: torch.Tensor,
                    key_positions: torch.Tensor, scale: float, causal: bool = True) -> torch.Tensor:
    """fp32 softmax probabilities [B, H, Q, K] of RoPE'd queries against keys, causal or (OFT) over every
    key (a side computation: layer outputs always come from SDPA). Reports its matmul as the ``probe`` phase."""
    b, h, nq, d = q.shape
    flops.add(flops.attention_flops(b, h, nq, k.shape[2], d) // 2, phase="probe")  # Q K^T only
    scores = torch.matmul(q.float(), k.float().transpose(-1, -2)) * scale
    if causal:
        scores = scores.masked_fill(key_positions[None, :] > query_positions[:, None], float("-inf"))
    return scores.softmax(dim=-1)  # -inf -> exactly 0


@dataclass
class AttentionCapture:
    """Request fp32 head-resolved softmax probabilities of one layer for query rows with
    position >= query_start. Filled by forward: ``probs`` [B, H, Q, K], the rows in position order.

    Any object with the same ``check(num_layers, end)`` and ``observe(layer_idx, q, k, positions,
    key_positions, scale, causal)`` methods can be passed as ``capture`` (e.g. a probe of every layer)."""

    layer: int
    query_start: int = 0
    probs: torch.Tensor | None = None

    def check(self, num_layers: int, end: int) -> None:
        if not 0 <= self.layer < num_layers:
            raise ValueError(f"capture layer {self.layer} out of range [0, {num_layers})")
        if end <= self.query_start:
            raise ValueError(f"no query row has position >= query_start={self.query_start}")

    def observe(self, layer_idx: int, q: torch.Tensor, k: torch.Tensor, positions: torch.Tensor,
                key_positions: torch.Tensor, scale: float, causal: bool = True) -> None:
        if layer_idx == self.layer:
            self.record(q, k, positions, key_positions, scale, causal)

    def record(self, q: torch.Tensor, k: torch.Tensor, positions: torch.Tensor,
               key_positions: torch.Tensor, scale: float, causal: bool = True) -> None:
        rows = (positions >= self.query_start).nonzero().squeeze(1)
        if rows.numel() == 0:
            raise ValueError(f"no query row has position >= query_start={self.query_start}")
        self.probs = attention_probs(q[:, :, rows], k, positions[rows], key_positions, scale, causal)


class AttentionPlan(NamedTuple):
    """Per-forward attention inputs shared by all layers (depend only on positions)."""

    cos: torch.Tensor  # [S, head_dim] ([B, 1, S, head_dim] for per-row positions), activation dtype
    sin: torch.Tensor
    mask: torch.Tensor | None  # bool [S, K] ([B, 1, S, K] for per-row positions), True = attend
    is_causal: bool
    key_positions: torch.Tensor  # [K]
    end: int  # last position + 1
    causal: bool = True  # False: every row attends to every row (OFT's decoder)


def attention_plan(positions: torch.Tensor, head_dim: int, rope_theta: float,
                   dtype: torch.dtype, cached: bool, causal: bool = True) -> AttentionPlan:
    """Validate positions and build RoPE tables and the SDPA mask. With a cache, keys are slots
    0..last; without, keys are the rows themselves (increasing positions => causal by index).

    Positions are [S], shared by the batch, or [B, S], one row of positions per batch row (batched
    streams decoding at their own lengths; needs the cache): a row attends to its slots up to its position.
    `causal=False` (OpenVLA-OFT's bidirectional attention): every row attends to every key, the rows
    themselves, or with a cache slots 0..last (the caller writes them all, as a full forward does; a later
    forward of some rows then reads the others' K/V from it: OFT's K/V reuse, an approximation).
    """
    per_row = positions.ndim == 2
    if positions.ndim not in (1, 2) or positions.numel() == 0:
        raise ValueError(f"positions must be a non-empty [S] or [B, S] LongTensor, "
                         f"got shape {tuple(positions.shape)}")
    if per_row and not cached:
        raise ValueError("per-row positions [B, S] need a KV cache")
    s = positions.shape[-1]
    if bool((positions < 0).any()) or (s > 1 and not bool((positions[..., 1:] > positions[..., :-1]).all())):
        raise ValueError("positions must be non-negative and strictly increasing")
    # RoPE in fp32 as HF does, then cast to the activation dtype.
    exponent = torch.arange(0, head_dim, 2, device=positions.device).float() / head_dim
    inv_freq = 1.0 / (rope_theta ** exponent)
    freqs = positions.float()[..., None] * inv_freq
    emb = torch.cat((freqs, freqs), dim=-1)
    cos, sin = emb.cos().to(dtype), emb.sin().to(dtype)
    last = int(positions.max())
    if not causal:
        if per_row:
            raise ValueError("bidirectional attention (causal=False) takes positions [S] shared by the batch")
        keys = torch.arange(last + 1, device=positions.device) if cached else positions
        return AttentionPlan(cos, sin, None, False, keys, last + 1, causal=False)
    if per_row:
        key_positions = torch.arange(last + 1, device=positions.device)
        mask = key_positions[None, None, None, :] <= positions[:, None, :, None]
        return AttentionPlan(cos[:, None], sin[:, None], mask, False, key_positions, last + 1)
    if not cached:
        return AttentionPlan(cos, sin, None, s > 1, positions, last + 1)
    key_positions = torch.arange(last + 1, device=positions.device)
    if s == 1 or last + 1 == s:  # one query sees all slots 0..last; rows 0..S-1: plain causal
        return AttentionPlan(cos, sin, None, s > 1, key_positions, last + 1)
    mask = key_positions[None, :] <= positions[:, None]
    return AttentionPlan(cos, sin, mask, False, key_positions, last + 1)


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


class LlamaRMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.float()  # normalise in fp32, cast back before the weight, as HF
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(x.dtype)


class LlamaAttention(nn.Module):
    def __init__(self, config: LlamaConfig, layer_idx: int) -> None:
        super().__init__()
        self.layer_idx = layer_idx
        self.n_heads, self.n_kv = config.num_attention_heads, config.num_key_value_heads
        self.head_dim = config.head_dim
        self.scale = self.head_dim ** -0.5
        d, hd = config.hidden_size, config.head_dim
        self.q_proj = nn.Linear(d, self.n_heads * hd, bias=False)
        self.k_proj = nn.Linear(d, self.n_kv * hd, bias=False)
        self.v_proj = nn.Linear(d, self.n_kv * hd, bias=False)
        self.o_proj = nn.Linear(self.n_heads * hd, d, bias=False)

    def forward(self, x: torch.Tensor, positions: torch.Tensor, plan: AttentionPlan,
                cache: KVCache | None = None, capture: AttentionCapture | None = None) -> torch.Tensor:
        b, s, _ = x.shape
        q = self.q_proj(x).view(b, s, self.n_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, s, self.n_kv, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, s, self.n_kv, self.head_dim).transpose(1, 2)
        q = q * plan.cos + rotate_half(q) * plan.sin
        k = k * plan.cos + rotate_half(k) * plan.sin
        if cache is not None:
            k, v = cache.update(self.layer_idx, positions, k, v, plan.end)
        if self.n_kv != self.n_heads:  # GQA: each K/V head serves n_heads / n_kv query heads
            k = k.repeat_interleave(self.n_heads // self.n_kv, dim=1)
            v = v.repeat_interleave(self.n_heads // self.n_kv, dim=1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=plan.mask, is_causal=plan.is_causal,
                                             scale=self.scale)
        meter = flops.active()
        if meter is not None:
            weights = (self.q_proj.weight.numel() + self.k_proj.weight.numel()
                       + self.v_proj.weight.numel() + self.o_proj.weight.numel())
            meter.add(2 * b * s * weights
                      + flops.attention_flops(b, self.n_heads, s, k.shape[2], self.head_dim))
        if capture is not None:
            # Side computation only: the layer output above is untouched.
            capture.observe(self.layer_idx, q, k, positions, plan.key_positions, self.scale, plan.causal)
        return self.o_proj(out.transpose(1, 2).reshape(b, s, self.n_heads * self.head_dim))


class LlamaMLP(nn.Module):
    def __init__(self, config: LlamaConfig) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(config.hidden_size, config.intermediate_size, bias=False)
        self.up_proj = nn.Linear(config.hidden_size, config.intermediate_size, bias=False)
        self.down_proj = nn.Linear(config.intermediate_size, config.hidden_size, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        meter = flops.active()
        if meter is not None:
            weights = self.gate_proj.weight.numel() + self.up_proj.weight.numel() + self.down_proj.weight.numel()
            meter.add(2 * (x.numel() // x.shape[-1]) * weights)
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaDecoderLayer(nn.Module):
    """Pre-norm block, callable on its own: ``layer(hidden [B,S,D], positions [S], cache, capture,
    plan)``, with ``plan`` from ``attention_plan`` of the same positions; a custom loop that drops rows
    between layers passes the surviving rows' positions and rebuilds the plan."""

    def __init__(self, config: LlamaConfig, layer_idx: int) -> None:
        super().__init__()
        self.layer_idx = layer_idx
        self.self_attn = LlamaAttention(config, layer_idx)
        self.mlp = LlamaMLP(config)
        self.input_layernorm = LlamaRMSNorm(config.hidden_size, config.rms_norm_eps)
        self.post_attention_layernorm = LlamaRMSNorm(config.hidden_size, config.rms_norm_eps)

    def forward(self, hidden: torch.Tensor, positions: torch.Tensor, cache: KVCache | None,
                capture: AttentionCapture | None, plan: AttentionPlan) -> torch.Tensor:
        h = hidden + self.self_attn(self.input_layernorm(hidden), positions, plan, cache, capture)
        return h + self.mlp(self.post_attention_layernorm(h))


class LlamaModel(nn.Module):
    def __init__(self, config: LlamaConfig) -> None:
        super().__init__()
        self.config = config
        self.embed_tokens = nn.Embedding(config.vocab_size, config.hidden_size)
        self.layers = nn.ModuleList(
            LlamaDecoderLayer(config, i) for i in range(config.num_hidden_layers))
        self.norm = LlamaRMSNorm(config.hidden_size, config.rms_norm_eps)

    def forward(self, inputs_embeds: torch.Tensor, positions: torch.Tensor, cache: KVCache | None = None,
                capture: AttentionCapture | None = None, causal: bool = True) -> torch.Tensor:
        """Final normed hidden states [B, S, D] of rows at absolute ``positions`` ([S], or [B, S] per row);
        ``causal=False`` lets every row attend to every row (OFT)."""
        if inputs_embeds.ndim != 3 or positions.shape not in (inputs_embeds.shape[1:2], inputs_embeds.shape[:2]):
            raise ValueError(f"need inputs_embeds [B,S,D] and positions [S] or [B,S], got "
                             f"{tuple(inputs_embeds.shape)} and {tuple(positions.shape)}")
        if capture is not None and positions.ndim == 2:
            raise ValueError("attention capture needs positions shared by the batch ([S]); prefill batched "
                             "streams at the same positions (see generate_greedy's lengths)")
        positions = positions.to(device=inputs_embeds.device, dtype=torch.long)  # index_copy_
        plan = attention_plan(positions, self.config.head_dim, self.config.rope_theta,
                              inputs_embeds.dtype, cache is not None, causal)
        # Fail before any layer writes into the cache.
        if cache is not None:
            cache.check_end(plan.end)
            if cache.batch_size != inputs_embeds.shape[0]:
                raise ValueError(f"cache batch size {cache.batch_size} != "
                                 f"input batch size {inputs_embeds.shape[0]}")
        if capture is not None:
            capture.check(len(self.layers), plan.end)
        h = inputs_embeds
        for layer in self.layers:
            h = layer(h, positions, cache, capture, plan)
        return self.norm(h)


class LlamaForCausalLM(nn.Module):
    def __init__(self, config: LlamaConfig) -> None:
        super().__init__()
        self.config = config
        self.model = LlamaModel(config)
        self.lm_head = nn.Linear(config.hidden_size, config.vocab_size, bias=False)  # not tied

    def embed(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.model.embed_tokens(input_ids)

    def forward(self, inputs_embeds: torch.Tensor, positions: torch.Tensor, cache: KVCache | None = None,
                capture: AttentionCapture | None = None, logits_for: LogitsFor = "last",
                causal: bool = True) -> torch.Tensor:
        """Logits [B,S,V] ("all"), [B,1,V] ("last"), or final normed hidden states (None)."""
        if logits_for not in ("all", "last", None):
            raise ValueError(f"logits_for must be 'all', 'last' or None, got {logits_for!r}")
        h = self.model(inputs_embeds, positions, cache, capture, causal)
        if logits_for is None:
            return h
        return self.logits(h[:, -1:] if logits_for == "last" else h)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """lm_head on final normed hidden states [B, S, D] -> [B, S, V]."""
        flops.add(flops.linear_flops(hidden.shape[0] * hidden.shape[1], self.lm_head.weight))
        return self.lm_head(hidden)


@torch.no_grad()
def generate_greedy(model: LlamaForCausalLM, inputs_embeds: torch.Tensor, num_tokens: int,
                    cache_capacity: int | None = None,
                    capture: AttentionCapture | None = None,
                    lengths: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Prefill positions 0..S-1 (with ``capture``), then decode one token per step.
    Returns token ids [B, num_tokens] and the fp32 logits [B, V] that chose the first token.

    ``lengths`` [B]: batch rows of their own lengths, right-padded to S. Row b's first token comes from
    its row lengths[b] - 1 and its next tokens are fed at positions lengths[b], lengths[b] + 1, ... (they
    overwrite its padding in the cache, which its real rows never saw: they come after them).
    """
    if num_tokens < 1:
        raise ValueError(f"num_tokens must be >= 1, got {num_tokens}")
    b, s, _ = inputs_embeds.shape
    device = inputs_embeds.device
    if lengths is not None:
        lengths = torch.as_tensor(lengths, dtype=torch.long, device=device)
        if lengths.shape != (b,) or bool((lengths < 1).any()) or bool((lengths > s).any()):
            raise ValueError(f"lengths must be [B={b}] values in 1..{s}, got {lengths.tolist()}")
    cache = KVCache.for_config(model.config, b, cache_capacity or s + num_tokens,
                               inputs_embeds.dtype, device)
    with flops.phase("prefill"):
        if lengths is None:
            logits = model(inputs_embeds, torch.arange(s, device=device), cache, capture, "last")[:, -1]
        else:
            hidden = model(inputs_embeds, torch.arange(s, device=device), cache, capture, None)
            logits = model.logits(hidden[torch.arange(b, device=device), lengths - 1][:, None])[:, -1]
    with flops.phase("decode"):
        start = s if lengths is None else lengths
        return decode_greedy(model, logits, cache, start, num_tokens), logits.float()


@torch.no_grad()
def decode_greedy(model: LlamaForCausalLM, logits: torch.Tensor, cache: KVCache, start: int | torch.Tensor,
                  num_tokens: int) -> torch.Tensor:
    """Greedy tokens [B, num_tokens] after a prefill of positions 0..start-1 into ``cache`` whose
    last-row logits [B, V] choose the first token; token i is then fed at position start + i - 1
    (``start`` [B]: a start per batch row)."""
    if num_tokens < 1:
        raise ValueError(f"num_tokens must be >= 1, got {num_tokens}")
    tokens = [logits.argmax(dim=-1)]
    for step in range(1, num_tokens):
        if isinstance(start, torch.Tensor):
            pos = (start + step - 1)[:, None]
        else:
            pos = torch.tensor([start + step - 1], device=logits.device)
        logits = model(model.embed(tokens[-1][:, None]), pos, cache, None, "last")[:, -1]
        tokens.append(logits.argmax(dim=-1))
    return torch.stack(tokens, dim=1)
