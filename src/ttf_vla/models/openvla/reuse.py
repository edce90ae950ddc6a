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

import torch

from ...measure import flops
from ...fusion import StepCues
from ...reuse import (
    VLA_CACHE_TTF,
    attention_entropy,
    drop_counts,
    mask_to_positions,
    patch_cosine_similarity,
    reusable_mask,
    reuse_schedule,
    static_patch_mask,
)
from .actions import ACTION_DIM
from .adapter import OpenVLAInputs, scores_from
from .llama import AttentionCapture, KVCache, LlamaForCausalLM, attention_plan, attention_probs, decode_greedy
from .records import VISION_START, ReuseStep, StepOutput
from ...settings import InferenceSetting
from .tower_reuse import tower_features_with_reuse
from .vision import TOWERS, split_towers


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
        self.entropies: torch.Tensor | None = None  # VLA-Cache: last measured per-layer attention entropy [L]
        self.steps = 0  # steps since reset (VLA-Cache measures the entropies every `entropy_every` of them)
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

    def observe(self, layer_idx, q, k, positions, key_positions, scale, causal=True) -> None:
        if self.entropies is not None:
            self.entropies.append(attention_entropy(attention_probs(q, k, positions, key_positions, scale, causal)))
        if self.capture is not None:
            self.capture.observe(layer_idx, q, k, positions, key_positions, scale, causal)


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


@torch.inference_mode()
def reuse_step(model, pixel_values: torch.Tensor, input_ids: torch.Tensor, fusion, rgb, state: ReuseState) -> StepOutput:
    """One policy query of `model` (an OpenVLA) under a VLA-Cache or ttf-kqv setting."""
    setting, v = state.setting, state.setting.vla_cache
    pixel_values = model._check_inputs(pixel_values, input_ids)
    _check_step(model, input_ids, fusion, state)
    n = model.num_patches
    seq = VISION_START + n + input_ids.shape[1] - 1
    inputs = OpenVLAInputs(pixel_values, input_ids, rgb=rgb)
    ttf_pixels = model.ttf.fusion_pixels(fusion.config, inputs, 0) if fusion is not None else None

    # 1. vision towers (with their own K/V reuse for ttf-kqv:towers=1, by TTF's plan for this step)
    plan = tower_rows = None
    with flops.phase("vision"):
        if setting.reuse_towers:
            plan = fusion.plan(ttf_pixels, TOWERS)
            features, tower_rows = _towers(model, pixel_values, plan, state)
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

    # 3. token fusion (vla-cache+ttf: its masks follow what step 2 measured)
    record = None
    if plan is not None:
        features, record = fusion.apply(features, plan, ttf_pixels), plan
    elif fusion is not None:
        cues = StepCues(similarity, reusable) if v is not None else None
        features, record = fusion.fuse(features, ttf_pixels, cues)

    # 4. which positions keep the cache's K/V, from which layer on
    drops, schedule = _drops(setting, reusable, record, state)

    # 5. the rows that enter the decoder; prefill into the episode's cache, decode, crop
    embeds, positions = model.ttf.decoder_rows(features, inputs, drops.get(0))
    cache = _episode_cache(state, model.language_model, seq, n, embeds.dtype, embeds.device)
    layer, source, rows = _attention_request(setting, fusion)
    capture = model.ttf.attention_capture(layer, inputs) if layer is not None else None
    measure_entropy = v is not None and state.steps % v.entropy_every == 0
    probe = ReuseProbe(capture, entropy=measure_entropy)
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
        scores = scores_from(capture.probs, n, source, rows)
        if fusion is not None:
            fusion.observe_attention(scores)  # vla-cache+ttf: VLA-Cache's importance itself
        state.importance = scores if v is not None else None
    if measure_entropy:
        state.entropies = torch.stack([e[0] for e in probe.entropies])
    if v is not None:
        state.frame = frame
    state.steps += 1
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
    if setting.ttf is None and fusion is not None:
        raise ValueError(f"setting {setting.kind!r} fuses no tokens: pass fusion=None")
    if fusion is not None:
        wanted = VLA_CACHE_TTF if setting.vla_cache is not None else None  # what the fusion's masks must follow
        if fusion.reuse_setting != wanted:
            raise ValueError(f"setting {setting.kind!r} needs a TTF state for {wanted or 'plain TTF masks'}; this "
                             f"one's masks come from {fusion.source.label} (for {fusion.reuse_setting or 'plain TTF'})")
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
    if setting.kv_reuse and not record.is_keyframe:
        fused_in_both = torch.stack([~record.recompute[t][0] for t in TOWERS]).all(dim=0)
        if bool(fused_in_both.any()):
            return {0: mask_to_positions(fused_in_both, VISION_START)}, None
    return {}, None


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


def _towers(model, pixel_values: torch.Tensor, plan, state: ReuseState):
    """ttf-kqv:towers=1: each tower computes only the patches TTF's plan recomputes (all on a keyframe,
    storing every block's K/V for the next steps)."""
    if not plan.is_keyframe and state.towers is None:
        raise RuntimeError("ttf-kqv: a non-keyframe step without the towers' K/V of a previous step (no silent fallback)")
    if plan.is_keyframe:
        state.towers = {name: [] for name in TOWERS}
    inputs = split_towers(pixel_values)
    features, rows = {}, {}
    for name, tower in model.vision_backbone.towers.items():
        keep = None if plan.is_keyframe else plan.recompute[name][0]
        features[name], rows[name] = tower_features_with_reuse(tower, inputs[name], keep, state.towers[name])
    return features, rows
