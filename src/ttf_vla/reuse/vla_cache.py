"""VLA-Cache's selection rules as pure tensor functions: batch-first, no model knowledge, no state.

Patch index = row * grid + col (row-major), as in `ttf_vla.fusion`. A sequence position is
``vision_start + patch index`` (OpenVLA: vision tokens at positions 1..256).
"""

from __future__ import annotations

import torch

from ..fusion.detectors import topk_mask

COSINE_EPS = 1e-8  # |a| |b| + eps in the cosine denominator (an all-black patch is never "static")
ENTROPY_EPS = 1e-10  # row-normalisation, log and min-max epsilons of the entropy schedule


def patchify(images: torch.Tensor, patch_size: int) -> torch.Tensor:
    """[B, C, H, W] -> [B, N, patch_size * patch_size * C], each block flattened as (row, col, channel)."""
    if images.dim() != 4:
        raise ValueError(f"images must be [B, C, H, W], got shape {tuple(images.shape)}")
    b, c, h, w = images.shape
    if h % patch_size or w % patch_size:
        raise ValueError(f"image {h}x{w} is not a whole number of {patch_size}-pixel patches")
    gh, gw = h // patch_size, w // patch_size
    blocks = images.reshape(b, c, gh, patch_size, gw, patch_size).permute(0, 2, 4, 3, 5, 1)
    return blocks.reshape(b, gh * gw, patch_size * patch_size * c)


def patch_cosine_similarity(current: torch.Tensor, previous: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Cosine similarity of each flattened raw patch between two frames: [B, 3, H, W] x 2 -> [B, N] float32.

    The frames are the raw uint8 images (values 0..255, any dtype); computed in float64 and returned
    as float32: dot / (|a| |b| + 1e-8).
    """
    if current.shape != previous.shape:
        raise ValueError(f"current frame {tuple(current.shape)} and previous frame {tuple(previous.shape)} differ in shape")
    a = patchify(current.double(), patch_size)
    b = patchify(previous.double(), patch_size)
    dot = (a * b).sum(-1)
    return (dot / (a.norm(dim=-1) * b.norm(dim=-1) + COSINE_EPS)).float()


def static_patch_mask(similarity: torch.Tensor, threshold: float, topk: int) -> torch.Tensor:
    """Static patches: similarity >= threshold, the `topk` most similar of those. [B, N] -> [B, N] bool.

    Equal similarities keep patch order (a stable sort), so ties go to the lower patch index.
    """
    if similarity.dim() != 2:
        raise ValueError(f"similarity must be [B, N], got shape {tuple(similarity.shape)}")
    passing = similarity >= threshold
    ranked = torch.where(passing, similarity, torch.full_like(similarity, float("-inf")))
    k = min(topk, similarity.shape[1])
    return topk_mask(ranked, k) & passing


def reusable_mask(static: torch.Tensor, importance: torch.Tensor, evict_topk: int) -> torch.Tensor:
    """Task-relevant eviction: static patches minus the `evict_topk` most important ones. [B, N] bool."""
    if static.shape != importance.shape:
        raise ValueError(f"static mask {tuple(static.shape)} and importance {tuple(importance.shape)} differ in shape")
    return static & ~topk_mask(importance, evict_topk)


def mask_to_positions(mask: torch.Tensor, vision_start: int) -> torch.Tensor:
    """One sample's [N] bool mask -> sorted sequence positions (LongTensor)."""
    if mask.dim() != 1:
        raise ValueError(f"expected one sample's [N] mask, got shape {tuple(mask.shape)}")
    return mask.nonzero().flatten() + vision_start


def attention_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Mean row entropy of one layer's attention: [B, heads, Q, K] probabilities -> [B] float32.

    Head mean, each row re-normalised to sum 1 (rows are already softmax rows; this guards rounding),
    entropy -sum p log(p + 1e-10) per row, mean over the rows present.
    """
    if probs.dim() != 4:
        raise ValueError(f"attention must be [B, heads, queries, keys], got shape {tuple(probs.shape)}")
    p = probs.float().mean(dim=1)
    p = torch.nan_to_num(p / (p.sum(dim=-1, keepdim=True) + ENTROPY_EPS), nan=0.0)
    return -(p * torch.log(p + ENTROPY_EPS)).sum(dim=-1).mean(dim=-1)


def reuse_schedule(entropies: torch.Tensor, growth_factor: float) -> torch.Tensor:
    """Per-layer reuse ratio from per-layer attention entropy: [L] -> [L] float32.

    Min-max normalise over layers, reuse = 1 - normalised entropy, then scan the layers in order and
    damp every increase: reuse_l = reuse_{l-1} + growth_factor * (reuse_l - reuse_{l-1}).
    """
    if entropies.dim() != 1 or entropies.numel() == 0:
        raise ValueError(f"entropies must be a non-empty [layers] tensor, got shape {tuple(entropies.shape)}")
    e = entropies.float()
    reuse = (1.0 - (e - e.min()) / (e.max() - e.min() + ENTROPY_EPS)).tolist()
    for i in range(1, len(reuse)):
        delta = reuse[i] - reuse[i - 1]
        if delta > 0:
            reuse[i] = reuse[i - 1] + delta * growth_factor
    return torch.tensor(reuse, dtype=torch.float32)


def drop_counts(schedule: torch.Tensor, layers: tuple[int, ...], reusable: int) -> dict[int, int]:
    """How many reusable positions (the first ones, in position order) are dropped from each layer on.

    At layer l: max(1, int(reuse_l * n)), never fewer than an earlier layer dropped (a dropped row stays
    dropped), never more than n. No reusable position: no layer drops anything ({}).
    """
    if reusable <= 0:
        return {}
    counts: dict[int, int] = {}
    dropped = 0
    for layer in layers:
        if not 0 <= layer < schedule.numel():
            raise ValueError(f"reuse layer {layer} is outside the schedule of {schedule.numel()} layers")
        wanted = max(1, int(float(schedule[layer]) * reusable))
        dropped = min(reusable, max(dropped, wanted))
        counts[layer] = dropped
    return counts
