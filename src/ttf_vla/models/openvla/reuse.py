"""Reuse across steps inside OpenVLA: VLA-Cache, TTF on VLA-Cache, and direct K/V reuse (ttf-kqv).

All three keep one decoder `KVCache` per episode (in `ReuseState`, owned by the policy). Position p
lives in slot p, so a position that is not recomputed at some layer simply keeps the K/V that an
earlier step wrote there, and every computed row keeps its true RoPE position.

- VLA-Cache: reusable positions = static patches of the raw frame minus the previous step's most
  important ones; at each reuse layer (2, 6, 9, 11) the first max(1, int(reuse_l * n)) of them leave
  the prefill, per the previous step's entropy schedule. Layers before the first reuse layer
  recompute everything.
- ttf-kqv: on a non-keyframe step the positions whose token TTF fused in both towers never enter the
  decoder: their K/V at every layer are the cache's. Optionally (`reuse_towers`) each vision tower
  does the same with its own per-block K/V, per tower mask.
- After decoding, the cache is cropped back to the prefill length for the next step.

A reuse step without a previous cache raises; with nothing to reuse, a step runs exactly the
baseline's computation (bit-identical outputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ... import flops
from ...fusion import combine_masks, pixel_change_mask, topk_mask
from ...reuse import (
    ImportanceFusion,
    InferenceSetting,
    attention_entropy,
    drop_counts,
    mask_to_positions,
    patch_cosine_similarity,
    reusable_mask,
    reuse_schedule,
    static_patch_mask,
)
from .actions import ACTION_DIM
from .llama import AttentionCapture, KVCache, LlamaForCausalLM, attention_plan, attention_probs, decode_greedy
from .vision import TOWERS

VISION_START = 1  # as in model.py: [BOS] + patches + prompt


@dataclass
class ReuseStep:
    """What was reused at one step (batch of one)."""

    drops: dict[int, list[int]]  # layer -> sequence positions not computed from that layer on
    prefill_rows: int  # rows that entered the decoder's first layer
    sequence: int  # prefill length S
    tower_rows: dict[str, int] | None = None  # rows each tower computed (reuse_towers only)
    schedule: list[float] | None = None  # VLA-Cache's per-layer reuse ratios used at this step

    @property
    def kv_positions(self) -> list[int]:
        """Positions whose K/V came from the previous step at one layer or more."""
        return sorted(set().union(*self.drops.values())) if self.drops else []


class ReuseState:
    """Per-episode reuse state for one policy: the decoder cache and what the next step compares with."""

    def __init__(self, setting: InferenceSetting):
        if not setting.reuses_kv:
            raise ValueError(f"setting {setting.kind!r} reuses no K/V; it needs no ReuseState")
        self.setting = setting
        self.reset()

    def reset(self) -> None:
        self.cache: KVCache | None = None
        self.frame: torch.Tensor | None = None  # VLA-Cache: previous raw frame (uint8 values), [1, 3, H, W]
        self.importance: torch.Tensor | None = None  # VLA-Cache: previous importance scores [1, N]
        self.entropies: torch.Tensor | None = None  # VLA-Cache: previous per-layer attention entropy [L]
        self.pixels = None  # reuse_towers: previous TTF pixel input, to plan the towers before fusing
        self.scores: torch.Tensor | None = None  # reuse_towers: previous TTF relevance scores
        self.towers: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] | None = None  # per block K/V
        self.last: ReuseStep | None = None


class ReuseProbe:
    """Attention side computations of one prefill: the relevance capture, and (VLA-Cache) the mean
    row entropy of every layer. Layer outputs are untouched."""

    def __init__(self, capture: AttentionCapture | None, entropy: bool):
        self.capture = capture
        self.entropies: list[torch.Tensor] | None = [] if entropy else None

    def check(self, num_layers: int, end: int) -> None:
        if self.capture is not None:
            self.capture.check(num_layers, end)

    def observe(self, layer_idx, q, k, positions, key_positions, scale) -> None:
        if self.entropies is not None:
            self.entropies.append(attention_entropy(attention_probs(q, k, positions, key_positions, scale)))
        if self.capture is not None:
            self.capture.observe(layer_idx, q, k, positions, key_positions, scale)


@torch.no_grad()
def prefill_with_drops(
    lm: LlamaForCausalLM,
    embeds: torch.Tensor,
    positions: torch.Tensor,
    cache: KVCache,
    drops: dict[int, torch.Tensor],
    probe=None,
    logits_for: str = "last",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Prefill rows `embeds` [B, S, D] at `positions`, removing at each layer l of `drops` the rows whose
    position is in drops[l] (from that layer on). The removed rows' K/V at those layers are whatever the
    cache holds. Returns the logits of the surviving rows ([B, 1, V] for "last", [B, S', V] for "all")
    and the surviving positions."""
    model, config = lm.model, lm.config
    positions = positions.to(device=embeds.device, dtype=torch.long)
    end = int(positions[-1]) + 1
    cache.check_end(end)
    if probe is not None:
        probe.check(len(model.layers), end)
    h, plan = embeds, None
    for i, layer in enumerate(model.layers):
        if i in drops:
            keep = ~torch.isin(positions, drops[i].to(positions.device))
            if not bool(keep[-1]):
                raise ValueError("the last prefill row (whose output is the first action token) cannot be dropped")
            h, positions, plan = h[:, keep], positions[keep], None
        if plan is None:
            plan = attention_plan(positions, config.head_dim, config.rope_theta, h.dtype, cached=True)
        h = layer(h, positions, cache, probe, plan)
    h = model.norm(h)
    return lm.logits(h[:, -1:] if logits_for == "last" else h), positions


def reuse_step(model, pixel_values: torch.Tensor, input_ids: torch.Tensor, fusion, rgb, state: ReuseState):
    """One policy query of `model` (an OpenVLA) under a VLA-Cache or ttf-kqv setting."""
    from .model import StepOutput  # model.py imports this module lazily

    setting, v = state.setting, state.setting.vla_cache
    _check_step(model, input_ids, fusion, state)
    n = model.num_patches
    seq = VISION_START + n + input_ids.shape[1] - 1
    ttf_pixels = model._fusion_pixels(fusion, pixel_values, rgb) if setting.kv_reuse else None

    # 1. vision towers (with their own K/V reuse for ttf-kqv:towers=1)
    planned = tower_rows = None
    with flops.phase("vision"):
        if setting.reuse_towers:
            planned = _plan_recompute(fusion, ttf_pixels, state)
            features, tower_rows = _towers(model, pixel_values, planned, state)
        else:
            features = model.vision_backbone(pixel_values)

    # 2. VLA-Cache: static patches of the raw frame, minus the previous step's most important ones
    frame = similarity = reusable = None
    if v is not None:
        frame = _raw_frame(rgb, pixel_values)
        if state.frame is not None:
            similarity = patch_cosine_similarity(frame, state.frame, v.patch_size)
            static = static_patch_mask(similarity, v.static_threshold, v.static_topk)
            reusable = reusable_mask(static, state.importance, v.evict_topk)

    # 3. token fusion
    record = None
    if isinstance(fusion, ImportanceFusion):
        features, record = fusion.fuse(features, similarity, reusable)
    elif fusion is not None:
        features, record = fusion.fuse(features, ttf_pixels)
        if planned is not None and any(not torch.equal(planned[t], record.recompute[t]) for t in TOWERS):
            raise RuntimeError("internal error: the towers' reuse plan differs from TTF's recompute mask")

    # 4. which positions keep the cache's K/V, from which layer on
    drops, schedule = _drops(setting, reusable, record, state)

    # 5. the rows that enter the decoder; prefill into the episode's cache, decode, crop
    embeds, positions = _decoder_inputs(model, features, input_ids, drops.get(0))
    cache = _episode_cache(state, model.language_model, seq, n, embeds.dtype, embeds.device)
    layer, source, rows = _attention_request(setting, fusion)
    capture = AttentionCapture(layer=layer, query_start=VISION_START + n) if layer is not None else None
    probe = ReuseProbe(capture, entropy=v is not None)
    later = {layer: p for layer, p in drops.items() if layer > 0}
    lm = model.language_model
    with flops.phase("prefill"):
        if later:
            logits = prefill_with_drops(lm, embeds, positions, cache, later, probe)[0][:, -1]
        else:
            logits = lm(embeds, positions, cache, probe, "last")[:, -1]
    with flops.phase("decode"):
        token_ids = decode_greedy(lm, logits, cache, seq, ACTION_DIM)
    cache.crop(seq)

    # 6. what the next step compares with
    if capture is not None:
        scores = model.relevance(capture.probs, source, rows)
        if fusion is not None:
            fusion.observe_attention(scores)  # vla-cache+ttf: VLA-Cache's importance itself
        state.importance = scores if v is not None else None
        state.scores = scores if setting.reuse_towers else None
    if v is not None:
        state.entropies = torch.stack([e[0] for e in probe.entropies])
        state.frame = frame
    if setting.reuse_towers:
        state.pixels = ttf_pixels
    state.last = ReuseStep(
        drops={layer: p.tolist() for layer, p in drops.items()},
        prefill_rows=int(positions.numel()),
        sequence=seq,
        tower_rows=tower_rows,
        schedule=None if schedule is None else schedule.tolist(),
    )
    return StepOutput(token_ids, logits.float(), record, state.last)


def _check_step(model, input_ids: torch.Tensor, fusion, state: ReuseState) -> None:
    """Refuse, before any state changes, a step that cannot run or would have to fall back."""
    setting = state.setting
    if input_ids.shape[0] != 1:
        raise ValueError(f"VLA-Cache and ttf-kqv run one episode stream at a time (batch 1), got batch {input_ids.shape[0]}")
    if setting.ttf is not None and fusion is None:
        raise ValueError(f"setting {setting.kind!r} needs its TTF state (fusion=) at every step")
    model.check_setting(setting)
    if setting.vla_cache is not None and state.frame is not None:
        if state.importance is None or state.entropies is None:
            raise RuntimeError("VLA-Cache has a previous frame but no previous attention (no silent fallback)")
        if state.cache is None:
            raise RuntimeError("VLA-Cache has a previous frame but no previous decoder cache (no silent fallback)")
    if setting.kv_reuse and not fusion.next_is_keyframe and state.cache is None:
        raise RuntimeError("ttf-kqv: a non-keyframe step but no previous decoder cache (no silent fallback)")


def _drops(setting: InferenceSetting, reusable, record, state: ReuseState) -> tuple[dict[int, torch.Tensor], torch.Tensor | None]:
    """{layer: sorted positions not computed from that layer on} and VLA-Cache's schedule (or None)."""
    v = setting.vla_cache
    if reusable is not None:
        candidates = mask_to_positions(reusable[0], VISION_START)
        schedule = reuse_schedule(state.entropies, v.growth_factor)
        counts = drop_counts(schedule, v.reuse_layers, candidates.numel())
        return {layer: candidates[:count] for layer, count in counts.items()}, schedule
    if setting.kv_reuse and not record.keyframe:
        fused_in_both = torch.stack([~record.recompute[t][0] for t in TOWERS]).all(dim=0)
        if bool(fused_in_both.any()):
            return {0: mask_to_positions(fused_in_both, VISION_START)}, None
    return {}, None


def _decoder_inputs(model, features: dict[str, torch.Tensor], input_ids: torch.Tensor, skipped: torch.Tensor | None):
    """Embeddings and positions of the rows that enter the decoder: all of them, or all but `skipped`
    (whose patches then need no projector either)."""
    n = model.num_patches
    with flops.phase("projector"):
        tokens = torch.cat([features[t] for t in TOWERS], dim=-1)
        if skipped is not None:
            kept = torch.ones(n, dtype=torch.bool, device=tokens.device)
            kept[skipped.to(tokens.device) - VISION_START] = False
            tokens = tokens[:, kept]
        patches = model.projector(tokens)
    embeds = model.embed_sequence(input_ids, patches)
    seq = VISION_START + n + input_ids.shape[1] - 1
    if skipped is None:
        return embeds, torch.arange(seq, device=embeds.device)
    device = embeds.device
    vision = kept.nonzero().flatten().to(device) + VISION_START
    return embeds, torch.cat([torch.zeros(1, dtype=torch.long, device=device), vision, torch.arange(VISION_START + n, seq, device=device)])


def _attention_request(setting: InferenceSetting, fusion) -> tuple[int | None, str, int | None]:
    """(layer, rows source, max text rows) of the one captured layer, or layer None when nobody needs it."""
    if setting.vla_cache is not None:
        v = setting.vla_cache
        return v.attention_layer, "text", v.max_text_rows
    if fusion is not None and fusion.needs_attention:
        c = fusion.config
        return c.attention_layer, c.attention_source, c.max_text_rows
    return None, "text", None


def _raw_frame(rgb: torch.Tensor | None, pixel_values: torch.Tensor) -> torch.Tensor:
    """The 224x224 RGB frame as its uint8 values (float64): VLA-Cache compares raw patches."""
    if rgb is None:
        raise ValueError("VLA-Cache compares raw frames: pass rgb= (the [B, 3, H, W] image in [0, 1])")
    if rgb.shape[0] != pixel_values.shape[0] or rgb.shape[-2:] != pixel_values.shape[-2:]:
        raise ValueError(f"rgb {tuple(rgb.shape)} does not match pixel_values {tuple(pixel_values.shape)}")
    return (rgb.to(pixel_values.device).double() * 255.0).round()


def _episode_cache(state: ReuseState, lm: LlamaForCausalLM, seq: int, num_patches: int, dtype, device) -> KVCache:
    """The episode's cache with room for this prompt and the action tokens (the capacity a fresh
    `generate_greedy` would use, so a full prefill runs on identically laid out tensors). A new prompt
    length gets a new cache that keeps the BOS and vision slots: they precede the prompt, so under causal
    attention their K/V never depend on it."""
    capacity = seq + ACTION_DIM
    old = state.cache
    if old is not None and old.capacity == capacity and old.k[0].dtype == dtype and old.k[0].device == device:
        return old
    new = KVCache.for_config(lm.config, 1, capacity, dtype, device)
    if old is not None:
        keep = VISION_START + num_patches
        for layer in range(len(new.k)):
            new.k[layer][:, :, :keep] = old.k[layer][:, :, :keep].to(device=device, dtype=dtype)
            new.v[layer][:, :, :keep] = old.v[layer][:, :, :keep].to(device=device, dtype=dtype)
        new.length = keep
    state.cache = new
    return new


# --- ttf-kqv inside the vision towers ------------------------------------------------------------


def _plan_recompute(fusion, pixels, state: ReuseState) -> dict[str, torch.Tensor] | None:
    """TTF's recompute masks for this step, before the towers run (None on a keyframe). The same rules as
    `TemporalFusion.fuse`, on the same inputs; the step checks that fusion then agrees."""
    if fusion.next_is_keyframe:
        return None
    c = fusion.config
    if state.pixels is None or state.towers is None:
        raise RuntimeError("ttf-kqv: a non-keyframe step without the previous step's pixels or tower K/V (no silent fallback)")
    pixel_changed = {t: None for t in TOWERS}
    if c.uses_pixels:
        if isinstance(pixels, torch.Tensor):
            shared = pixel_change_mask(pixels, state.pixels, c.tau, c.patch_size)
            pixel_changed = {t: shared for t in TOWERS}
        else:
            pixel_changed = {t: pixel_change_mask(pixels[t], state.pixels[t], c.tau, c.patch_size) for t in TOWERS}
    attention = None
    if c.uses_attention:
        if state.scores is None:
            raise RuntimeError("ttf-kqv: a non-keyframe step without the previous step's attention (no silent fallback)")
        attention = topk_mask(state.scores, c.topk)
    return {t: combine_masks(c.mode, pixel_changed[t], attention) for t in TOWERS}


def _towers(model, pixel_values: torch.Tensor, planned, state: ReuseState):
    backbone = model.vision_backbone
    inputs = {"dino": (backbone.featurizer, pixel_values[:, :3]), "siglip": (backbone.fused_featurizer, pixel_values[:, 3:])}
    if planned is None:
        state.towers = {}
    features, rows = {}, {}
    for name, (tower, images) in inputs.items():
        keep = None if planned is None else planned[name][0]
        if planned is None:
            state.towers[name] = []
        features[name], rows[name] = tower_features_with_reuse(tower, images, keep, state.towers[name])
    return features, rows


def check_tower(tower) -> None:
    """The towers' K/V reuse re-implements timm's ViT block; refuse anything else."""
    blocks = getattr(tower, "blocks", None)
    if blocks is None or len(blocks) < 2:
        raise ValueError("K/V reuse in a tower needs a timm VisionTransformer with at least 2 blocks")
    for block in blocks:
        attn = getattr(block, "attn", None)
        if type(block).__name__ != "Block" or type(attn).__name__ != "Attention" or getattr(attn, "gate", None) is not None:
            raise ValueError(f"K/V reuse in a tower supports timm's plain ViT Block/Attention, got {type(block).__name__}")
        if not attn.fused_attn:
            raise ValueError("K/V reuse in a tower needs timm's fused attention (TIMM_FUSED_ATTN must not disable it)")


def tower_features_with_reuse(tower, images: torch.Tensor, keep: torch.Tensor | None, kv: list) -> tuple[torch.Tensor, int]:
    """Second-to-last block features [B, N, D] (prefix tokens dropped), as `vision.tower_features`.

    keep None: every row is computed (bit-identical to timm) and each block's K/V are stored in `kv`.
    keep [N] bool: only the prefix tokens and the kept patches are computed; the other patches' K/V
    come from `kv` (the last step that computed them) and their output rows are zero (TTF replaces
    them by the previous fused token). The discarded last block is not run.
    """
    check_tower(tower)
    x = tower.norm_pre(tower.patch_drop(tower._pos_embed(tower.patch_embed(images))))
    prefix = tower.num_prefix_tokens
    rows = None
    if keep is not None:
        if len(kv) != len(tower.blocks) - 1:
            raise RuntimeError("ttf-kqv: the tower has no K/V from a previous step (no silent fallback)")
        rows = torch.cat([torch.arange(prefix, device=x.device), keep.nonzero().flatten().to(x.device) + prefix])
        x = x[:, rows]
    for i, block in enumerate(tower.blocks[:-1]):
        x = _block(block, x, rows, kv, i)
    if rows is None:
        return x[:, prefix:], x.shape[1]
    out = x.new_zeros(x.shape[0], keep.numel(), x.shape[-1])
    out[:, keep.to(x.device)] = x[:, prefix:]
    return out, x.shape[1]


def _block(block, x: torch.Tensor, rows: torch.Tensor | None, kv: list, index: int) -> torch.Tensor:
    """timm's Block.forward with the attention's K/V read from / written to the per-episode store."""
    attn = block.attn
    h = block.norm1(x)
    b, t, _ = h.shape
    qkv = attn.qkv(h).reshape(b, t, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.unbind(0)
    q, k = attn.q_norm(q), attn.k_norm(k)
    if rows is None:
        kv.append((k.clone(), v.clone()))  # all rows: attend exactly as timm does
        keys, values = k, v
    else:
        keys, values = kv[index]
        keys[:, :, rows] = k
        values[:, :, rows] = v
    flops.add(flops.attention_flops(b, attn.num_heads, t, keys.shape[2], attn.head_dim))
    o = F.scaled_dot_product_attention(q, keys, values)
    o = attn.proj_drop(attn.proj(attn.norm(o.transpose(1, 2).reshape(b, t, attn.attn_dim))))
    x = x + block.drop_path1(block.ls1(o))
    return x + block.drop_path2(block.ls2(block.mlp(block.norm2(x))))
