"""Tests for the plain-PyTorch Llama decoder: parity with transformers, KV cache, partial positions,
attention capture and error messages. Tiny fp32 models, single thread, fixed seeds."""

from __future__ import annotations

import pytest
import torch

from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from ttf_vla.measure import flops
from ttf_vla.models.openvla.llama import (
    AttentionCapture,
    KVCache,
    LlamaConfig,
    LlamaForCausalLM,
    attention_plan,
    decode_greedy,
    generate_greedy,
)

torch.set_num_threads(1)

VOCAB, HIDDEN, INTER, LAYERS, HEADS = 300, 64, 128, 3, 4
ATOL = 1e-5


def tiny_config(kv_heads: int) -> LlamaConfig:
    return LlamaConfig(vocab_size=VOCAB, hidden_size=HIDDEN, intermediate_size=INTER,
                       num_hidden_layers=LAYERS, num_attention_heads=HEADS,
                       num_key_value_heads=kv_heads, max_position_embeddings=128)


def hf_model(kv_heads: int, attn: str = "eager"):
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    cfg = transformers.LlamaConfig(vocab_size=VOCAB, hidden_size=HIDDEN, intermediate_size=INTER,
                                   num_hidden_layers=LAYERS, num_attention_heads=HEADS,
                                   num_key_value_heads=kv_heads, rms_norm_eps=1e-6, rope_theta=10000.0,
                                   max_position_embeddings=128, tie_word_embeddings=False,
                                   attn_implementation=attn)
    model = transformers.LlamaForCausalLM(cfg).eval()
    with torch.no_grad():  # non-trivial norm weights so the cast/multiply order is exercised
        for name, p in model.named_parameters():
            if name.endswith("layernorm.weight") or name == "model.norm.weight":
                p.add_(0.1 * torch.randn_like(p))
    return model


def pair(kv_heads: int, attn: str = "eager"):
    hf = hf_model(kv_heads, attn)
    ours = LlamaForCausalLM(tiny_config(kv_heads)).eval()
    ours.load_state_dict(hf.state_dict(), strict=True)  # names must match exactly
    return ours, hf


def random_model(kv_heads: int = 2, seed: int = 0) -> LlamaForCausalLM:
    torch.manual_seed(seed)
    model = LlamaForCausalLM(tiny_config(kv_heads)).eval()
    with torch.no_grad():
        for p in model.parameters():  # O(1) logits keep fp32 reduction noise well under ATOL
            p.copy_(0.1 * torch.randn_like(p) + (1.0 if p.ndim == 1 else 0.0))
    return model


def embeds(b: int, s: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, s, HIDDEN, generator=g)


def hf_logits(hf, x: torch.Tensor, positions: torch.Tensor, **kw):
    pos = positions[None].expand(x.shape[0], -1)
    # An explicit all-ones mask stops transformers v5 from reading a position jump as a new
    # packed sequence: we want plain causal attention by index, as ours does without a cache.
    mask = torch.ones(x.shape[:2], dtype=torch.long)
    return hf(inputs_embeds=x, position_ids=pos, attention_mask=mask, use_cache=False, **kw)


@pytest.mark.parametrize("kv_heads", [2, HEADS])
@pytest.mark.parametrize("attn", ["eager", "sdpa"])
@torch.no_grad()
def test_logits_match_transformers(kv_heads: int, attn: str) -> None:
    ours, hf = pair(kv_heads, attn)
    x, pos = embeds(2, 13), torch.arange(13)
    ref = hf_logits(hf, x, pos).logits
    torch.testing.assert_close(ours(x, pos, logits_for="all"), ref, atol=ATOL, rtol=0)
    torch.testing.assert_close(ours(x, pos), ref[:, -1:], atol=ATOL, rtol=0)
    # Same result when prefilling into a cache (is_causal fast path over cache slots).
    cache = KVCache.for_config(ours.config, 2, 32)
    torch.testing.assert_close(ours(x, pos, cache, logits_for="all"), ref, atol=ATOL, rtol=0)
    assert cache.length == 13
    hidden = ours(x, pos, logits_for=None)
    torch.testing.assert_close(ours.lm_head(hidden), ref, atol=ATOL, rtol=0)


@torch.no_grad()
def test_gapped_positions_without_cache_match_transformers() -> None:
    ours, hf = pair(2)
    pos = torch.cat([torch.arange(0, 11), torch.arange(20, 31)])
    x = embeds(2, pos.numel())
    ref = hf_logits(hf, x, pos).logits
    torch.testing.assert_close(ours(x, pos, logits_for="all"), ref, atol=ATOL, rtol=0)


@torch.no_grad()
def test_meta_device_build_and_assign_load() -> None:
    _, hf = pair(2)
    with torch.device("meta"):
        ours = LlamaForCausalLM(tiny_config(2))
    assert len(list(ours.buffers())) == 0
    ours.load_state_dict(hf.state_dict(), strict=True, assign=True)
    assert not any(p.is_meta for p in ours.parameters())
    x, pos = embeds(1, 9), torch.arange(9)
    torch.testing.assert_close(ours(x, pos, logits_for="all"), hf_logits(hf, x, pos).logits,
                               atol=ATOL, rtol=0)


@pytest.mark.parametrize("kv_heads", [2, HEADS])
@pytest.mark.parametrize("layer,query_start", [(0, 0), (1, 5), (2, 12)])
@torch.no_grad()
def test_capture_matches_transformers_eager(kv_heads: int, layer: int, query_start: int) -> None:
    ours, hf = pair(kv_heads, "eager")
    x, pos = embeds(2, 13), torch.arange(13)
    ref = hf_logits(hf, x, pos, output_attentions=True).attentions[layer][:, :, query_start:]
    cap = AttentionCapture(layer=layer, query_start=query_start)
    with_cap = ours(x, pos, capture=cap, logits_for="all")
    assert cap.probs.dtype == torch.float32 and cap.probs.shape == (2, HEADS, 13 - query_start, 13)
    torch.testing.assert_close(cap.probs, ref, atol=ATOL, rtol=0)
    assert torch.all(cap.probs.triu(query_start + 1) == 0)  # masked keys: exactly zero
    assert torch.equal(with_cap, ours(x, pos, logits_for="all"))


def bidirectional_mask(x: torch.Tensor) -> torch.Tensor:
    """A 4D additive mask of zeros: transformers takes a 4D mask as it is, so every row sees every key
    (what OpenVLA-OFT's fork does by turning SDPA's causal flag off)."""
    return torch.zeros(x.shape[0], 1, x.shape[1], x.shape[1])


@pytest.mark.parametrize("attn", ["eager", "sdpa"])
@torch.no_grad()
def test_bidirectional_forward_matches_transformers_with_a_full_mask(attn: str) -> None:
    ours, hf = pair(2, attn)
    x, pos = embeds(2, 13), torch.arange(13)
    ref = hf(inputs_embeds=x, position_ids=pos[None].expand(2, -1), attention_mask=bidirectional_mask(x),
             use_cache=False).logits
    bidirectional = ours(x, pos, logits_for="all", causal=False)
    torch.testing.assert_close(bidirectional, ref, atol=ATOL, rtol=0)
    # Not the causal result: the first row now sees the last.
    assert (bidirectional[:, 0] - ours(x, pos, logits_for="all")[:, 0]).abs().max() > 1e-3


@torch.no_grad()
def test_bidirectional_capture_matches_transformers_eager_and_sees_later_keys() -> None:
    ours, hf = pair(2, "eager")
    x, pos = embeds(2, 13), torch.arange(13)
    ref = hf(inputs_embeds=x, position_ids=pos[None].expand(2, -1), attention_mask=bidirectional_mask(x),
             use_cache=False, output_attentions=True).attentions[1][:, :, 5:]
    cap = AttentionCapture(layer=1, query_start=5)
    ours(x, pos, capture=cap, logits_for=None, causal=False)
    torch.testing.assert_close(cap.probs, ref, atol=ATOL, rtol=0)
    later = torch.ones(8, 13, dtype=torch.bool).triu(6)  # keys after each query row (positions 5..12)
    assert bool((cap.probs[..., later] > 0).all())


@torch.no_grad()
def test_bidirectional_rows_read_the_others_keys_from_the_cache_and_per_row_positions_are_refused() -> None:
    model = random_model()
    x, pos = embeds(1, 12), torch.arange(12)
    full = model(x, pos, logits_for=None, causal=False)
    cache = KVCache.for_config(model.config, 1, 12)
    torch.testing.assert_close(model(x, pos, cache, logits_for=None, causal=False), full, atol=ATOL, rtol=0)
    # Nothing changed: rows 3, 7, 11 recomputed on the cached K/V of the others give the full forward's rows.
    rows = torch.tensor([3, 7, 11])
    torch.testing.assert_close(model(x[:, rows], rows, cache, logits_for=None, causal=False), full[:, rows], atol=ATOL, rtol=0)
    # Those rows see the cached rows after them too (bidirectional): a stale key there changes row 3.
    cache.k[0][:, :, 9] += 1.0
    assert (model(x[:, rows], rows, cache, logits_for=None, causal=False)[:, 0] - full[:, 3]).abs().max() > 1e-4
    with pytest.raises(ValueError, match="bidirectional attention"):
        attention_plan(torch.arange(6)[None], model.config.head_dim, 1e4, x.dtype, cached=True, causal=False)


@torch.no_grad()
def test_capture_never_changes_logits_with_cache_and_partial_rows(copy_cache) -> None:
    model = random_model()
    x, pos = embeds(1, 20), torch.arange(20)
    cache = KVCache.for_config(model.config, 1, 24)
    model(x, pos, cache)
    sub = torch.tensor([2, 3, 4, 15, 16, 19])
    plain = model(x[:, sub], sub, copy_cache(cache), logits_for="all")
    cap = AttentionCapture(layer=1, query_start=10)
    captured = model(x[:, sub], sub, copy_cache(cache), capture=cap, logits_for="all")
    assert torch.equal(plain, captured)
    assert cap.probs.shape == (1, HEADS, 3, 20)  # the rows of positions 15, 16 and 19
    torch.testing.assert_close(cap.probs.sum(-1), torch.ones(1, HEADS, 3))
    assert torch.all(cap.probs[:, :, 0, 16:] == 0) and torch.all(cap.probs[:, :, 1, 17:] == 0)
    # generate_greedy applies the capture to the prefill only.
    cap = AttentionCapture(layer=2, query_start=18)
    generate_greedy(model, x, 3, capture=cap)
    assert cap.probs.shape == (1, HEADS, 2, 20)


@pytest.mark.parametrize("kv_heads", [2, HEADS])
@torch.no_grad()
def test_kv_cache_decoding_matches_full_recompute(kv_heads: int) -> None:
    model = random_model(kv_heads)
    b, s, n = 2, 10, 6
    x = embeds(b, s)
    # Reference: recompute the whole sequence without a cache at every step.
    seq, ref_tokens, ref_logits = x, [], []
    for _ in range(n):
        logits = model(seq, torch.arange(seq.shape[1]))[:, -1]
        ref_logits.append(logits)
        ref_tokens.append(logits.argmax(-1))
        seq = torch.cat([seq, model.embed(ref_tokens[-1][:, None])], dim=1)
    ref_tokens = torch.stack(ref_tokens, 1)
    assert len(set(ref_tokens.flatten().tolist())) > 1  # the test would be weak on a constant output
    # Cached: prefill then one row per step at its position.
    cache = KVCache.for_config(model.config, b, s + n)
    logits = model(x, torch.arange(s), cache)[:, -1]
    for step in range(n):
        torch.testing.assert_close(logits, ref_logits[step], atol=ATOL, rtol=0)
        assert torch.equal(logits.argmax(-1), ref_tokens[:, step])
        pos = torch.tensor([s + step])
        logits = model(model.embed(ref_tokens[:, step : step + 1]), pos, cache)[:, -1]
    tokens, first = generate_greedy(model, x, n)
    assert tokens.dtype == torch.long and tokens.shape == (b, n)
    assert torch.equal(tokens, ref_tokens)
    assert first.dtype == torch.float32
    torch.testing.assert_close(first, ref_logits[0], atol=ATOL, rtol=0)


@pytest.mark.parametrize("kv_heads", [2, HEADS])
@torch.no_grad()
def test_partial_positions_against_cache_match_full_forward(kv_heads: int) -> None:
    model = random_model(kv_heads)
    s = 31
    x, pos = embeds(2, s), torch.arange(s)
    full = model(x, pos, logits_for="all")
    cache = KVCache.for_config(model.config, 2, 40)
    model(x, pos, cache)
    subsets = [torch.arange(26, 31), torch.arange(3, 8),
               torch.cat([torch.arange(0, 11), torch.arange(20, 31)]), torch.tensor([17])]
    for sub in subsets:
        part = model(x[:, sub], sub, cache, logits_for="all")
        torch.testing.assert_close(part, full[:, sub], atol=ATOL, rtol=0)
    assert cache.length == s
    # Without the cache the same rows see only each other, so the result differs: the cached
    # K/V of the left-out rows really are used above.
    sub = torch.arange(3, 8)
    assert not torch.allclose(model(x[:, sub], sub, logits_for="all"), full[:, sub], atol=1e-3)


@torch.no_grad()
def test_cache_crop_and_rewrite(copy_cache) -> None:
    model = random_model()
    x = embeds(1, 12)
    full = model(x, torch.arange(12), logits_for="all")
    cache = KVCache.for_config(model.config, 1, 16)
    model(x[:, :12], torch.arange(12), cache)
    snapshot = copy_cache(cache)
    cache.crop(8)
    assert cache.length == 8 and snapshot.length == 12
    out = model(x[:, 8:], torch.arange(8, 12), cache, logits_for="all")
    torch.testing.assert_close(out, full[:, 8:], atol=ATOL, rtol=0)
    assert cache.length == 12
    # The clone is independent of later writes.
    model(embeds(1, 4, seed=7), torch.arange(8, 12), cache)
    assert not torch.equal(cache.k[0], snapshot.k[0])
    torch.testing.assert_close(model(x[:, 11:], torch.tensor([11]), snapshot), full[:, 11:], atol=ATOL, rtol=0)


@pytest.mark.parametrize("kv_heads", [2, HEADS])
@torch.no_grad()
def test_flop_count_equals_torch_flop_counter(kv_heads: int) -> None:
    """Our per-call counts equal FlopCounterMode's for the decoder's matmuls: projections, MLP, attention
    (full, cached, gapped rows), lm_head and the capture's side matmul. The math SDPA backend makes
    attention visible to FlopCounterMode as matmuls."""
    model = random_model(kv_heads)
    x = embeds(2, 14)
    cache = KVCache.for_config(model.config, 2, 20)
    calls = [
        lambda: model(x, torch.arange(14), logits_for="all"),
        lambda: model(x[:, :10], torch.arange(10), cache, AttentionCapture(layer=1, query_start=4)),
        lambda: model(x[:, [3, 5, 12]], torch.tensor([3, 5, 12]), cache, logits_for="all"),
        lambda: generate_greedy(model, x, 4, capture=AttentionCapture(layer=2, query_start=8)),
    ]
    for call in calls:
        meter = flops.Meter()
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as reference, flops.metering(meter):
            call()
        assert meter.total == reference.get_total_flops() > 0


@torch.no_grad()
def test_decode_greedy_continues_a_prefill_as_generate_greedy_does() -> None:
    model = random_model()
    x = embeds(1, 9)
    tokens, first = generate_greedy(model, x, 5)
    cache = KVCache.for_config(model.config, 1, 14)
    logits = model(x, torch.arange(9), cache)[:, -1]
    assert torch.equal(decode_greedy(model, logits, cache, 9, 5), tokens)
    assert torch.equal(logits.float(), first)
    meter = flops.Meter()
    with flops.metering(meter):
        generate_greedy(model, x, 3)
    assert set(meter.flops) == {"prefill", "decode"} and set(meter.ms) == {"prefill", "decode"}


@torch.no_grad()
def test_rows_of_their_own_lengths_generate_what_each_row_generates_alone() -> None:
    model = random_model()
    lengths = [9, 5, 7]
    rows = [embeds(1, n, seed=i) for i, n in enumerate(lengths)]
    padded = torch.cat([torch.cat([r, torch.full((1, 9 - r.shape[1], HIDDEN), 3.0)], dim=1) for r in rows])
    tokens, first = generate_greedy(model, padded, 5, lengths=torch.tensor(lengths))
    for i, row in enumerate(rows):
        alone_tokens, alone_first = generate_greedy(model, row, 5)
        assert torch.equal(tokens[i : i + 1], alone_tokens)
        assert torch.allclose(first[i : i + 1], alone_first, atol=ATOL)
    with pytest.raises(ValueError, match="lengths must be"):
        generate_greedy(model, padded, 5, lengths=torch.tensor([9, 10, 1]))


@torch.no_grad()
def test_per_row_positions_write_and_read_each_rows_own_slots(copy_cache) -> None:
    model = random_model()
    x = embeds(2, 6)
    cache = KVCache.for_config(model.config, 2, 8)
    model(x, torch.arange(6), cache)
    step = embeds(2, 1, seed=5)
    together = model(step, torch.tensor([[4], [5]]), copy_cache(cache))[:, -1]
    for row, position in enumerate((4, 5)):
        own = copy_cache(cache)
        own.k, own.v = [k[row : row + 1] for k in own.k], [v[row : row + 1] for v in own.v]
        own.batch_size = 1
        alone = model(step[row : row + 1], torch.tensor([position]), own)[:, -1]
        assert torch.allclose(together[row : row + 1], alone, atol=ATOL)
    with pytest.raises(ValueError, match=r"per-row positions \[B, S\] need a KV cache"):
        model(step, torch.tensor([[4], [5]]))
    with pytest.raises(ValueError, match="attention capture needs positions shared"):
        model(step, torch.tensor([[4], [5]]), copy_cache(cache), capture=AttentionCapture(layer=0))


@torch.no_grad()
def test_layer_callable_on_its_own() -> None:
    model = random_model()
    x, pos = embeds(1, 9), torch.arange(9)
    h = x
    plan = attention_plan(pos, model.config.head_dim, model.config.rope_theta, x.dtype, cached=False)
    for layer in model.model.layers:
        h = layer(h, pos, None, None, plan)
    torch.testing.assert_close(model.lm_head(model.model.norm(h)), model(x, pos, logits_for="all"),
                               atol=ATOL, rtol=0)


def test_config_dict_round_trip_and_hf_dict() -> None:
    cfg = tiny_config(2)
    assert cfg.head_dim == 16
    assert LlamaConfig.from_dict(cfg.to_dict()) == cfg
    assert LlamaConfig() == LlamaConfig.from_dict({})
    hf = hf_model(2).config.to_dict()  # v5 dict: rope_parameters, head_dim, many unknown keys
    assert LlamaConfig.from_dict(hf) == cfg
    assert LlamaConfig.from_dict({**hf, "num_key_value_heads": None}).num_key_value_heads == HEADS
    legacy = {**cfg.to_dict(), "rope_theta": 500000.0, "rope_scaling": None, "foo": 1}
    assert LlamaConfig.from_dict(legacy).rope_theta == 500000.0


@pytest.mark.parametrize("kwargs,match", [
    (dict(hidden_size=66), "divisible by num_attention_heads"),
    (dict(num_key_value_heads=3), "divisible by num_key_value_heads"),
    (dict(num_hidden_layers=0), "num_hidden_layers must be a positive int"),
    (dict(vocab_size=-1), "vocab_size must be a positive int"),
    (dict(rms_norm_eps=0.0), "must be positive"),
    (dict(hidden_size=24, num_attention_heads=8, num_key_value_heads=8), "even"),
])
def test_bad_config_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LlamaConfig(**{**tiny_config(2).to_dict(), **kwargs})


def test_unsupported_hf_dict_raises() -> None:
    base = tiny_config(2).to_dict()
    with pytest.raises(ValueError, match="tie_word_embeddings"):
        LlamaConfig.from_dict({**base, "tie_word_embeddings": True})
    with pytest.raises(ValueError, match="head_dim"):
        LlamaConfig.from_dict({**base, "head_dim": 32})
    with pytest.raises(NotImplementedError, match="RoPE"):
        LlamaConfig.from_dict({**base, "rope_scaling": {"rope_type": "linear", "factor": 2.0}})


@torch.no_grad()
def test_runtime_errors() -> None:
    model = random_model()
    x = embeds(1, 6)
    cache = KVCache.for_config(model.config, 1, 6)
    model(x, torch.arange(6), cache)
    with pytest.raises(ValueError, match="exceeds KV cache capacity 6"):
        model(x[:, :1], torch.tensor([6]), cache)
    assert cache.length == 6  # nothing written by the failed call
    with pytest.raises(ValueError, match="exceeds KV cache capacity"):
        generate_greedy(model, x, 4, cache_capacity=8)
    with pytest.raises(ValueError, match="capture layer 3 out of range"):
        model(x, torch.arange(6), capture=AttentionCapture(layer=LAYERS))
    with pytest.raises(ValueError, match="capture layer -1 out of range"):
        model(x, torch.arange(6), capture=AttentionCapture(layer=-1))
    with pytest.raises(ValueError, match="query_start=6"):
        model(x, torch.arange(6), capture=AttentionCapture(layer=0, query_start=6))
    with pytest.raises(ValueError, match="strictly increasing"):
        model(x[:, :3], torch.tensor([0, 2, 2]))
    with pytest.raises(ValueError, match="positions"):
        model(x, torch.arange(5))
    with pytest.raises(ValueError, match="batch size"):
        model(embeds(2, 6), torch.arange(6), KVCache.for_config(model.config, 1, 8))
    with pytest.raises(ValueError, match="logits_for"):
        model(x, torch.arange(6), logits_for="first")
    with pytest.raises(ValueError, match="num_tokens"):
        generate_greedy(model, x, 0)
